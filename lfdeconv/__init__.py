"""lfdeconv: exact, fast 3D light-field deconvolution."""
from ._version import __version__

