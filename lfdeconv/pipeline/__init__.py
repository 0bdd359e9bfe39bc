"""A run, stage by stage: plan the inputs, load or simulate the PSF, build the projector, reconstruct, write outputs."""
