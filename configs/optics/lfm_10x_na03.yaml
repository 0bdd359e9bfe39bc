# Light-field microscope: 10x / NA 0.3 dry objective, 125 µm f/15 square lenslet array,
# 6.5 µm camera pixels behind a 0.78x relay (15 pixels per lenslet), 525 nm emission.
# Lengths in micrometres. Typical depths: -150 ... 150 µm.
magnification: 10.0
na: 0.3
immersion_index: 1.0
wavelength_um: 0.525
tube_lens_f_um: 200000.0
pitch_um: 125.0
f_microlens_um: 1875.0       # f/15
pixel_um: 6.5
relay_magnification: 0.78    # 6.5 µm / 0.78 = 8.333 µm effective pixel, 125 / 8.333 = 15 px
grid: square
apodization: aplanatic
