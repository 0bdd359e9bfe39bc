# The run `lfdeconv demo` performs. lfdeconv reads it from its packaged copy, lfdeconv/config/demo.yaml;
# configs/demo.yaml is the same file, byte for byte (tests/config/test_config.py keeps them equal).
# Simulates a small square-grid light-field PSF (7 x 7 px lenslets), images a bead phantom with
# Poisson noise, computes the exact Ht, reconstructs with Richardson-Lucy and writes the volume,
# the ground truth, the image, the PSF, a figure, the metrics and this config (resolved) to
# runs/demo. Run it as `lfdeconv run configs/demo.yaml` or simply `lfdeconv demo`.
seed: 0
dtype: float32
device: cpu
psf:
  simulate:
    optics: small            # preset in configs/optics/small.yaml
  transpose_mode: exact
  save: psf.npz              # keep the PSF: configs/from_files.yaml reads it
scene:
  depths_um: [-6.0, -3.0, 0.0, 3.0, 6.0]
  background: 2.0            # photons per pixel, part of the model (never subtracted)
reconstruction:
  method: rl
  iterations: 40
data:
  synthetic:
    phantom: beads
    size: [63, 63]           # 9 x 9 lenslets
    count: 12
    photons: 300.0
output:
  dir: runs/demo
  figure: demo.png
