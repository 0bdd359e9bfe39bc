# Hexagonal light-field microscope: 20x / NA 0.5 water objective, 97.5 µm hexagonal lenslets
# (15 px of 6.5 µm between nearest neighbours, rows along x), f-number matched, 525 nm.
# Period rectangle: n_y x n_x = 26 x 15 pixels (sqrt(3)*15 = 25.98: rows resampled by 0.07 %).
magnification: 20.0
na: 0.5
immersion_index: 1.33
wavelength_um: 0.525
tube_lens_f_um: 200000.0
pitch_um: 97.5
f_microlens_um: 1950.0       # f/20
pixel_um: 6.5
grid: hex
apodization: aplanatic
