# A hexagonal, non-square geometry: small hexagonal lenslets (period 14 x 8 pixels), a shell phantom,
# accelerated Richardson-Lucy.
#   lfdeconv run configs/hex.yaml
# Gradient reconstruction with total variation instead (slower per iteration):
#   lfdeconv run configs/hex.yaml --set reconstruction.method=gradient --set reconstruction.regularizer.tv=0.001
seed: 1
dtype: float32
device: cpu
psf:
  simulate:
    optics: small_hex        # preset in configs/optics/small_hex.yaml
  transpose_mode: exact
scene:
  depths_um: [-4.0, 0.0, 4.0]
  background: 1.0
reconstruction:
  method: rl_accelerated
  iterations: 60
  stop:
    rel_change: 1.0e-5
  # used by method: gradient
  optimizer: adam
  step_size: 0.05
  loss: poisson
  regularizer:
    tv: 0.0
data:
  synthetic:
    phantom: shells
    size: [70, 64]           # 5 x 8 periods of 14 x 8 pixels
    count: 6
    photons: 300.0
output:
  dir: runs/hex
  figure: hex.png
