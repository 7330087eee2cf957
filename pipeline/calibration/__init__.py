"""Camera calibration: marker detection, bundle adjustment, rigid and similarity transforms."""
