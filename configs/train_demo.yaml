# Trains a small unrolled network for the demo's geometry (configs/demo.yaml: the `small` optics,
# depths [-6, -3, 0, 3, 6] µm, 63 x 63 px images), for `lfdeconv demo` with
#   lfdeconv train configs/train_demo.yaml
#   lfdeconv demo --set reconstruction.method=network --set reconstruction.network=runs/train_demo/model.pt
# Every key is optional but data.depths_um; unknown keys are errors that name the key. Override any key
# from the command line: --set section.key=value.
version: 1
seed: 0
device: auto               # CUDA where there is one, else the CPU
dtype: float32

data:
  psf:
    simulate:
      optics: small        # preset in configs/optics/small.yaml, as the demo
    transpose_mode: exact
  depths_um: [-6.0, -3.0, 0.0, 3.0, 6.0]
  image_size: [63, 63]     # 9 x 9 lenslets
  scenes:
    kinds: [beads, tubes, shells, blobs]
    count: [4, 20]
    photons: [100.0, 1000.0]   # the demo images 300 photons at the brightest pixel
    background: [1.0, 4.0]     # the demo's camera offset is 2
  batch_size: 4
  workers: 0

model:
  kind: unrolled           # RL steps on the exact operator, each with a small 3-D CNN correction
  steps: 4
  shared: false
  channels: 8
  layers: 2

optimizer:
  name: adam
  lr: 3.0e-3
  weight_decay: 0.0
  grad_clip: 1.0
  loss: nrmse

schedule:
  name: cosine
  warmup_steps: 20

steps: 600
checkpoint_every: 100
log_every: 25

evaluation:                # after training: the network against RL (40 iterations, as the demo) on held-out scenes
  scenes: 4
  seed: 10000
  rl_iterations: 40

output:
  dir: runs/train_demo
