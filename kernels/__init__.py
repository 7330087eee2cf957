"""Device code only: Taichi and Warp kernels. No file I/O, no stage logic."""
