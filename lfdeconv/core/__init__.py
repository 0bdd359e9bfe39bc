"""What every stage shares: the PSF layout and its validation, the voxel grid, adjoint checks, host resources."""
