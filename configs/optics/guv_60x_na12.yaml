# The napari-LF vesicle data (examples/guv): 60x / 1.2 NA water objective, 200 mm tube lens,
# 100 µm pitch f = 2500 µm square lenslets with a 1:1 relay, 6.5 µm camera pixels, 593 nm emission.
# The camera sees 100 / 6.5 = 15.38 pixels per lenslet, which is not a whole number: this file
# describes the *camera*; a run with data.raw rectifies the frame and simulates the PSF for the
# rectified pixel (pitch / data.raw.pixels_per_lenslet), so it is used only through data.raw.
magnification: 60.0
na: 1.2
immersion_index: 1.35         # the data's README: medium index 1.35
wavelength_um: 0.593
tube_lens_f_um: 200000.0
pitch_um: 100.0
f_microlens_um: 2500.0
pixel_um: 6.5
relay_magnification: 1.0
grid: square
apodization: aplanatic
