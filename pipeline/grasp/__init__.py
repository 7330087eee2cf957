"""Grasp planning on the reconstructed scene: depth clean-up, candidate sampling, collision checks."""
