"""Raw camera frames: the lenslet lattice and its fit, rectification, the sensor model, synthetic white images."""
from lfdeconv.raw import lenslets, sensor

__all__ = ["lenslets", "sensor"]
