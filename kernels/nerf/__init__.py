"""Taichi kernels of the NeRF: hash encoding, MLP layers, spherical harmonics, volume rendering
and Adam, each forward next to its handwritten backward. Arrays are ti.ndarray arguments, so
the same kernels run in float32 for training and in float64 for the finite-difference tests."""
