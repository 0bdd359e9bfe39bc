"""Reconstruction algorithms: Richardson–Lucy and gradient-based, as nn.Modules."""
