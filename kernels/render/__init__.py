"""Warp ray tracer for synthetic glass scenes: optics, the path tracer, and per-view probes
(ground-truth depth, masks, the structured-light sensor model)."""
