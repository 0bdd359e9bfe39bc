# The napari-LF sea-urchin egg (../shared/data/napari-lf-sea-urchin, ReadMe_SeaUrchin.txt and metadata.txt):
# 20x / 0.5 NA dry objective, 200 mm tube lens, 125 µm pitch f = 2500 µm square lenslets with a 1:1 relay,
# Retiga 4000R camera with 7.4 µm pixels, 593 nm emission. The medium index 1.35 is the one its ReadMe gives
# (napari-LF's calibration used 1.36). 125 / 7.4 = 16.9 pixels per lenslet is not whole: this file
# describes the *camera*; a run with data.raw simulates the PSF for the rectified pixel.
magnification: 20.0
na: 0.5
immersion_index: 1.35
wavelength_um: 0.593
tube_lens_f_um: 200000.0
pitch_um: 125.0
f_microlens_um: 2500.0
pixel_um: 7.4
relay_magnification: 1.0
grid: square
apodization: aplanatic
