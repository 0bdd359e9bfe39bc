# Reconstruct from files: the PSF and the image that `lfdeconv demo` writes to runs/demo
# (run the demo first). Paths are relative to this file; output.dir to the working folder.
#   lfdeconv demo && lfdeconv run configs/from_files.yaml
seed: 0
dtype: float32
device: cpu
psf:
  file: ../runs/demo/psf.npz        # .npz, .tif or a Prevedel-style .mat (v5 or v7.3) holding H
  transpose_mode: exact
scene:
  depths_um: null                   # all depths the PSF file records
  roi: null                         # e.g. [3, 60, 5, 50], [y0, y1, x0, x1]: any start, the classes are rolled
  background: 2.0
reconstruction:
  method: rl_accelerated
  iterations: 60
  stop:
    rel_change: 1.0e-4
data:
  images: [../runs/demo/image.tif]  # each (y, x) or a time series (t, y, x), frame by frame
output:
  dir: runs/from_files
