"""Speckle removal before grasp planning: a floater goes, an object and the table stay."""

import numpy as np

from pipeline.grasp.speckles import remove_speckles


def test_floaters_go_objects_and_table_stay():
    depth = np.full((120, 160), 0.70, np.float32)
    depth[10:15, 10:15] = 0.55          # a 25-pixel floater 15 cm above the table
    depth[60:90, 60:90] = 0.62          # a 900-pixel object
    depth[40:42, 100:102] = np.nan      # a hole stays a hole
    depth[100:104, 130:134] = 0.695     # a 16-pixel bump 5 mm proud: part of the table
    out, removed = remove_speckles(depth, 150)
    assert removed == 25 and np.isnan(out[10:15, 10:15]).all()
    assert np.array_equal(out[60:90, 60:90], depth[60:90, 60:90])
    assert np.isnan(out[40:42, 100:102]).all() and np.isfinite(out).sum() == depth.size - 25 - 4
    assert out.dtype == np.float32
    same, none = remove_speckles(depth, 0)
    assert none == 0 and same is depth
    _, removed = remove_speckles(depth, 1000)  # the object is small enough now
    assert removed == 25 + 900
