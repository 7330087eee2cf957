"""Dex-NeRF pipeline: a declarative stage graph from posed images of glass to robot grasps."""

__version__ = "0.1.0"
