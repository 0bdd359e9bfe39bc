# Small, fast preset for tests and the demo: 20x / NA 0.5 water objective, 7-pixel square
# lenslets (45.5 µm, f-number matched), 525 nm. With depths (-6, -3, 0, 3, 6) µm and
# support_threshold=1e-2 the kernels are 35 x 35 px (2.4 % of the light cropped) and the
# simulation takes about a second on two cores; the default threshold 1e-3 gives 61 x 61 px.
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
