"""Figures: the run and demo figures, PSF and image summaries, lattice overlays, benchmark plots."""
