# A second real light field: napari-LF's sea-urchin egg (about 150 µm across), recorded with a
# 20x / 0.5 NA dry objective and 125 µm lenslets (16.9 camera pixels each). The data stay outside the
# project (no licence is stated): ../shared/data/napari-lf-sea-urchin, see its README.md. The run
# measures the lattice on the white image, rectifies the frame to 15 pixels per lenslet (0.42 µm in
# the sample), models the dark frame as the background and the white image as a gain, and
# reconstructs the egg's region on 13 planes 12 µm apart (napari-LF's spacing) around the native plane.
#   python -m lfdeconv run configs/sea_urchin.yaml
seed: 0
dtype: float32
device: cpu
psf:
  simulate:
    optics: optics/seaurchin_20x_na05.yaml
  transpose_mode: exact
scene:
  depths_um: [-72.0, -60.0, -48.0, -36.0, -24.0, -12.0, 0.0, 12.0, 24.0, 36.0, 48.0, 60.0, 72.0]
  roi: [285, 765, 285, 765]   # the egg (rectified pixels): 32 x 32 lenslets around it, on lenslet boundaries
  background: auto
data:
  raw:
    image: ../../shared/data/napari-lf-sea-urchin/light_field-X383Y456W1200.tif
    white: ../../shared/data/napari-lf-sea-urchin/radiometry_frame-X383Y456W1200.tif
    dark: ../../shared/data/napari-lf-sea-urchin/dark_frame-W1200.tif
    grid: square
    pixels_per_lenslet: 15
    flat: gain
output:
  dir: runs/sea_urchin
  figure: sea_urchin.png
