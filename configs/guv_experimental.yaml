# A real light field end to end: napari-LF's vesicle (examples/guv, BSD-3-Clause), recorded on a
# 60x / 1.2 NA light-field microscope. The run measures the lenslet lattice on the white
# (radiometry) image, rectifies the raw frame to 8 pixels per lenslet, simulates the PSF for the
# rectified pixel (12.5 µm, 0.208 µm in the sample), folds the white image's pixel sensitivity into
# the model as a gain, estimates the camera offset from the frame and reconstructs with RL.
#   lfdeconv run configs/guv_experimental.yaml
seed: 0
dtype: float32
device: cpu
psf:
  simulate:
    optics: optics/guv_60x_na12.yaml   # the camera's optics; the PSF follows the rectified pixel
  transpose_mode: exact
scene:
  # 10 planes 1 µm apart, as napari-LF's output_stack-10.tif (their slice order is reversed)
  depths_um: [-4.5, -3.5, -2.5, -1.5, -0.5, 0.5, 1.5, 2.5, 3.5, 4.5]
  background: auto          # the dark frame does not match this recording (see examples/guv/README.md)
reconstruction:
  method: rl
  iterations: 15            # napari-LF used 15 RL iterations
data:
  raw:
    image: ../examples/guv/Lightfield_GUVExperim1.tif
    white: ../examples/guv/Radiometry_GUVExperim1.tif
    grid: square
    pixels_per_lenslet: 8
    flat: gain
output:
  dir: runs/guv_experimental
  figure: guv.png
