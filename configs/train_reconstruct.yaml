# Gradient-based light-field reconstruction run as a training loop (scripts/train_reconstruct.py).
# Every key is optional (these are the defaults); unknown keys are errors that name the key.
# Override any key from the command line: --set section.key=value, or the shortcut flags
# (--steps, --lr, --optimizer, --tv, ...; see --help).
version: 1
seed: 0
output_dir: runs/train_reconstruct
overwrite: false

data:                     # measured data; leave psf and image null for the synthetic problem
  psf: null               # PSF file (npz, TIFF, MATLAB), layout (n_z, n_y, n_x, n_t, n_s)
  image: null             # light-field image TIFF (Y, X), in counts
  background: 0.0         # expected background counts per pixel (modelled, never subtracted)
  clamp_negative: false   # set negative pixels to 0 instead of refusing the image
  dtype: float32          # compute dtype: float32 or float64

synthetic:                # built from the seed when no data are given
  psf: random             # random (fast), simulate (wave-optics preset `optics`; ~10x slower), auto
  psf_shape: [3, 5, 5, 15, 15]   # random smooth PSF (n_z, n_y, n_x, n_t, n_s)
  optics: small           # simulator preset (configs/optics/small.yaml)
  depths_um: [-6.0, 0.0, 6.0]
  image_shape: [48, 48]
  beads: 6
  bead_sigma_px: 1.0
  photons: 200000.0       # expected counts from the beads in the whole image
  background: 2.0         # expected background counts per pixel

model:
  loss: poisson           # poisson (deviance per count) or least_squares (relative squared residual)
  nonnegativity: exp      # exp (multiplicative), softplus, square, or clamp (projection after each step)
  intensity_floor: 1.0e-6 # Poisson: model + 1e-6 * mean(data), keeps the loss finite at zero
  regularizer:            # weights on the volume relative to its mean flux, averaged per voxel
    tv: 0.0
    tv_kind: isotropic    # isotropic or anisotropic
    tv_lateral: 1.0
    tv_axial: 1.0
    tv_smoothing: 0.0
    l1: 0.0

optimizer:
  name: adam              # any torch.optim optimizer: adam, adamw, sgd, lbfgs, ...
  lr: null                # null: library default (adam 0.1, lbfgs 1.0)
  options: {}             # extra keyword arguments, e.g. {betas: [0.9, 0.99]} or {history_size: 20}

scheduler:
  name: cosine            # constant, cosine, step, exponential
  min_lr_factor: 0.05     # cosine: final lr = min_lr_factor * lr
  step_size: 100          # step: multiply by gamma every step_size steps
  gamma: 0.5              # step / exponential factor
  warmup_steps: 0         # linear warm-up steps before the schedule

train:
  steps: 300
  log_every: 50
  checkpoint_every: 100   # 0: only the final checkpoint
  threads: null           # torch threads (null: torch's default)
