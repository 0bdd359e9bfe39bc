# Small hexagonal preset for tests: 8-pixel hexagonal lenslets (52 µm), period 14 x 8 pixels
# (sqrt(3)*8 = 13.86: rows resampled by 1 %). Depths within about ±6 µm; support_threshold=1e-2
# gives 39 x 39 px kernels.
magnification: 20.0
na: 0.5
immersion_index: 1.33
wavelength_um: 0.525
tube_lens_f_um: 200000.0
pitch_um: 52.0
f_microlens_um: 1040.0       # f/20
pixel_um: 6.5
grid: hex
apodization: aplanatic
