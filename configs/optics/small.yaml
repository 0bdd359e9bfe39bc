# Small, fast preset for tests and the demo: 20x / NA 0.5 water objective, 7-pixel square
# lenslets (45.5 µm, f-number matched), 525 nm. Use a few depths within about ±8 µm;
# kernels stay below ~41 px and the simulation takes well under a second.
magnification: 20.0
na: 0.5
immersion_index: 1.33
wavelength_um: 0.525
tube_lens_f_um: 200000.0
pitch_um: 45.5               # 7 px of 6.5 µm
f_microlens_um: 910.0        # f/20 = M / (2 NA): matched to the objective's image-side NA
pixel_um: 6.5
grid: square
apodization: aplanatic
