"""Occupancy grids (Layer 1, Layer 2), ray casting kernels, likelihood fields."""
