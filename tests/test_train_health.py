"""The train stage's failure signal (metrics.json's `health`): which runs it warns about."""

from types import SimpleNamespace

import numpy as np

from pipeline.stages.train import _health


def _trainer(table: float, opaque_floor: bool = True):
    """A 10 x 10 x 10 density grid over a 1 m box whose bottom layer is dense over `table` of
    the floor plan."""
    density = np.zeros((10, 10, 10), np.float32)
    density[:, : int(round(10 * table)), 0] = 100.0
    grid = SimpleNamespace(to_numpy=lambda: density)
    return SimpleNamespace(density_grid=grid, box=np.array([[-0.5, -0.5, 0.0], [0.5, 0.5, 1.0]]),
                           cfg=SimpleNamespace(opaque_floor=opaque_floor))


def test_the_failing_seeds_views_warn_and_a_hard_view_of_a_good_run_does_not():
    # The failure reproduced (seed 1 with the fixes off): two views of the lowest ring 10.6 dB down.
    failed = _health(_trainer(1.0), {"psnr_test_per_view": [18.01, 15.69, 26.47, 26.45, 26.43, 26.12]}, 1.0)
    assert failed["psnr_test_spread_db"] > 10 and len(failed["warnings"]) == 1
    assert "held-out view 1" in failed["warnings"][0]
    # Layout 1, seed 1, the defaults: its 62-degree ring's view 3.5 dB down, and it lifts 10/10.
    good = _health(_trainer(1.0), {"psnr_test_per_view": [27.41, 27.77, 26.78, 27.10, 25.94, 23.40]}, 1.0)
    assert 3 < good["psnr_test_spread_db"] < 4 and good["warnings"] == []


def test_a_table_with_holes_warns_only_where_the_floor_is_opaque():
    holed = _health(_trainer(0.8), {}, 1.0)
    assert holed["floor_coverage"] == 0.8 and "covers only 80 %" in holed["warnings"][0]
    assert _health(_trainer(0.8, opaque_floor=False), {}, 1.0)["warnings"] == []
    assert _health(_trainer(1.0), {}, 1.0)["warnings"] == []
