"""Synthetic scenes: the object library, placement, lights, camera rigs and the printed board."""
