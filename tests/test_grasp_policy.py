"""Planning again from fresh samples when a planning ends with no collision-free grasp in force
closure (the cross-entropy method settled on grasps that are free but never in force closure)."""

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.grasp import policy
from pipeline.grasp.policy import PlanConfig, plan


def _planning(colliding, quality):
    return SimpleNamespace(colliding=np.array(colliding), robust_force_closure=np.array(quality, float))


@pytest.mark.parametrize("attempts, expect_runs, expect_pick", [(1, 1, 0), (2, 2, 1), (5, 3, 2)])
def test_plans_again_until_a_free_grasp_has_force_closure(monkeypatch, attempts, expect_runs, expect_pick):
    # run 0: free but no force closure; run 1: in force closure but colliding; run 2: both.
    runs = [_planning([False, False], [0.0, 0.0]), _planning([True, False], [0.9, 0.0]),
            _planning([False, True], [0.7, 1.0]), _planning([False], [1.0])]
    draws = []

    def fake(depth, camera, n, rng, *args, **kwargs):
        draws.append(rng.random())  # each planning draws on, from the one generator
        return runs[len(draws) - 1]

    monkeypatch.setattr(policy, "plan_grasps", fake)
    depth = np.full((40, 40), 0.7, np.float32)
    planned, _, _ = plan(depth, None, PlanConfig(attempts=attempts), np.random.default_rng(3))
    assert planned is runs[expect_pick] and len(draws) == expect_runs
    assert len(set(draws)) == len(draws)  # fresh samples each time, not the same draw again


def test_the_last_planning_is_kept_when_none_has_a_grasp(monkeypatch):
    monkeypatch.setattr(policy, "plan_grasps", lambda *a, **k: _planning([False], [0.0]))
    planned, _, _ = plan(np.full((40, 40), 0.7, np.float32), None, PlanConfig(attempts=3), np.random.default_rng(0))
    assert not (planned.robust_force_closure > 0).any()
