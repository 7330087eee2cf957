"""Clutter removal on a tiny pile of two objects (64 x 48 views): a lifted object leaves the world
and the next render, a round stops after two failures in a row, the NeRF methods update their
field between grasps, and a seeded round repeats itself."""

import json

import numpy as np
import pytest

PILE = """
[pipeline]
name = "t"
device = "cpu"
seed = 0

[stages.pile]
kind = "scene"
layout = "singulated"
objects = [{ shape = "bottle" }, { shape = "tumbler" }]
spp = 1
test_spp = 1
max_bounces = 6

[stages.pile.cameras]
width = 64
height = 48
elevations = [35, 60]
per_ring = [4, 3]
test_every = 0
"""

TRUTH = PILE + """
[stages.clear]
kind = "declutter"
inputs = ["pile"]
method = "truth"

[stages.clear.plan]
policy = "rank"
candidates = 200
"""


def _round(project, stage="clear") -> dict:
    return json.loads((project.root / "outputs" / "t" / stage / "round.json").read_text())


@pytest.mark.slow
def test_a_lifted_object_leaves_the_world_and_the_next_depth(project):
    project.stages(TRUTH + """
[stages.report]
kind = "declutter_report"
inputs = ["clear"]
""")
    code, _, err = project.cli("run")  # with the Rerun recording, as a user runs it
    assert code == 0, err
    r = _round(project)
    steps = r["steps"]
    lifted = [s for s in steps if s["outcome"] == "lifted"]
    assert lifted, [(s["outcome"], s["detail"]) for s in steps]
    first = lifted[0]
    assert first["removed"] == first["held"]
    later = [s for s in steps if s["step"] > first["step"]]
    if later:
        assert first["removed"] not in later[0]["objects"]
    assert r["cleared"] == len([s for s in steps if s["removed"]])
    assert r["declutter_rate"] == r["cleared"] / 2
    assert r["grasp_success_rate"] == len(lifted) / len([s for s in steps if s["outcome"]])
    assert r["end"] in ("clear", "failures", "no_grasp")
    if r["end"] == "clear":
        assert r["cleared"] + r["lost"] == 2
    out = project.root / "outputs" / "t" / "clear"
    assert sorted(p.name for p in (out / "steps").iterdir()) == sorted(
        f"{s['step']:02d}{end}" for s in steps for end in (".png", ".npy"))
    times = json.loads((out / "times.json").read_text())["steps"]
    assert len(times) == len(steps) and all({"capture", "planning"} <= t.keys() for t in times)

    # The depth camera no longer sees the lifted object: its pixels in the next step's depth
    # lie on the table (or on what was under it), farther away.
    from pipeline.scenes.recorded import RecordedScene
    from pipeline.declutter.pile import Pile

    scene = RecordedScene.load(project.root / "outputs" / "t" / "pile" / "gt")
    pile = Pile.of(scene, workspace=0.3)
    pile.poses.pop(first["removed"])
    from pipeline.cameras import Camera

    cam = Camera.from_json(json.loads((project.root / "outputs" / "t" / "pile" / "sensor" / "camera.json").read_text()))
    before, _, ids_before = scene.renderer(scene.objects).ground_truth(cam)
    after, _, ids_after = scene.renderer(pile.placed()).ground_truth(cam)
    gone = 1 + [o.name for o in scene.objects].index(first["removed"])
    assert (ids_before == gone).sum() > 50 and not (ids_after == gone).any()
    if later:  # the depth the next step planned on sees past where the object stood
        planned_on = np.load(out / "steps" / f"{later[0]['step']:02d}.npy")
        assert planned_on.shape == before.shape
        where = ids_before == gone
        farther = planned_on[where] - before[where]
        # (a vessel's inside bottom stands 4-6 mm over the table; its walls and rim far more)
        assert np.nanmedian(farther) > 0.003 and np.nanpercentile(farther, 75) > 0.02, farther

    assert (project.root / "outputs" / "t.rrd").stat().st_size > 0
    report = (project.root / "outputs" / "t" / "report" / "report.md").read_text()
    gsr = f"{100 * r['grasp_success_rate']:.1f}" if r["grasp_success_rate"] is not None else "-"
    assert f"| truth | singulated | 1 | 2 | {r['grasps']} | {r['lifted']} | {gsr} | {100 * r['declutter_rate']:.1f} |" \
        in report, report
    assert "| GIGA | opaque | packed | 83.5 | 84.3 |" in report
    metrics = json.loads((project.root / "outputs" / "t" / "report" / "metrics.json").read_text())
    assert metrics["methods"]["truth / singulated"]["cleared"] == r["cleared"]

    # The same seed gives the same round.
    code, _, err = project.cli("run", "--rerun", "off", "--force", "clear")
    assert code == 0, err
    assert _round(project) == r


@pytest.mark.slow
def test_a_round_ends_after_two_failures_in_a_row(project):
    # The robot stands 3 m away: no grasp is reachable, the pile stays as it is.
    project.stages(TRUTH + "\n[stages.clear.sim]\nrobot_base = [-3.0, 0.0, 0.0]\n")
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    r = _round(project)
    assert r["end"] == "failures" and r["grasps"] == 2 and r["lifted"] == 0 and r["cleared"] == 0
    assert [s["outcome"] for s in r["steps"]] == ["unreachable", "unreachable"]
    assert r["steps"][0]["objects"] == r["steps"][1]["objects"]
    assert r["declutter_rate"] == 0.0 and r["grasp_success_rate"] == 0.0


NERF_ROUND = PILE + """
[stages.nerf]
kind = "train"
inputs = ["pile"]
iterations = 120
target_samples = 4096

[stages.clear]
kind = "declutter"
inputs = ["pile", "nerf"]
method = "threshold"
update_steps = 50
views = 4

[stages.clear.plan]
policy = "rank"
candidates = 200

[stages.report]
kind = "declutter_report"
inputs = ["clear", "nerf"]
"""


@pytest.mark.slow
def test_the_threshold_method_updates_its_nerf_between_grasps_and_an_update_repeats_itself(project, monkeypatch):
    """The loop of a NeRF method: after each grasp the rig's views of the pile as it is now, and
    a warm-started update of the field on them, which repeats itself for a seed; one from scratch
    trains as long as the first field. A 120-step field of 64 x 48 views is a fog no grasp can be
    planned on, so its depth in the round is the pile's true depth of the first step."""
    from pipeline.declutter import nerf_update

    updates = []
    original, original_depth = nerf_update.PileNerf.update, nerf_update.PileNerf.depth

    def update(self, views, steps, seed, progress=None):
        before = {k: v.copy() for k, v in self.state.items()}
        ran = original(self, views, steps, seed, progress)
        updates.append((views.images.shape, ran, any(not np.array_equal(before[k], self.state[k])
                                                     for k in before if k.startswith("field/"))))
        return ran

    def true_depth(self, camera, method, threshold):
        return np.load(project.root / "outputs" / "t" / "pile" / "sensor" / "gt_depth.npy")

    monkeypatch.setattr(nerf_update.PileNerf, "update", update)
    monkeypatch.setattr(nerf_update.PileNerf, "depth", true_depth)
    project.stages(NERF_ROUND)
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    r = _round(project)
    assert r["schedule"] == {"first_nerf_steps": 120, "update_steps": 50, "views_per_update": 4}
    steps = r["steps"]
    assert len(steps) >= 2, [(s["outcome"], s["detail"]) for s in steps]
    assert steps[0]["nerf_steps"] == 0 and steps[0]["views"] == 7
    assert all(s["nerf_steps"] == 50 and s["views"] == 4 for s in steps[1:])
    assert updates == [((4, 48, 64, 3), 50, True)] * (len(steps) - 1)
    times = json.loads((project.root / "outputs" / "t" / "clear" / "times.json").read_text())["steps"]
    assert all("training" in t for t in times[1:]) and "training" not in times[0]
    assert times[0]["capture"] == 7 * 0.25 and times[1]["capture"] == 4 * 0.25
    # The report counts the first NeRF's training in the round's time.
    first = json.loads((project.root / "outputs" / "t" / "nerf" / ".pipeline.json").read_text())["timings"]["training"]
    metrics = json.loads((project.root / "outputs" / "t" / "report" / "metrics.json").read_text())
    counted = metrics["methods"]["threshold / singulated"]["training_seconds"]
    assert counted == pytest.approx(first + sum(t.get("training", 0.0) for t in times))

    import cv2

    from pipeline.formats.transforms import read_transforms
    from pipeline.nerf.trainer import Views

    out = project.root / "outputs" / "t"
    with np.load(out / "nerf" / "model.npz") as z:
        first = dict(z)
    cams, files, _ = read_transforms(out / "pile" / "transforms_train.json")
    images = np.stack([cv2.imread(str(f))[..., ::-1] for f in files]).astype(np.float32) / 255
    views = Views(images, np.stack([c.c2w for c in cams]).astype(np.float32),
                  np.array([[c.fx, c.fy, c.cx, c.cy] for c in cams], np.float32))
    a, b, c = (nerf_update.PileNerf(first) for _ in range(3))
    assert original(a, views, 30, seed=5) == 30 and original(b, views, 30, seed=5) == 30
    assert all(np.array_equal(a.state[k], b.state[k]) for k in a.state if k != "config")
    assert original(c, views, None, seed=5) == 120
    assert not np.array_equal(a.state["field/table"], c.state["field/table"])
    depth = original_depth(a, cams[0], "threshold", 15.0)
    assert depth.shape == (48, 64) and depth.dtype == np.float32


def test_a_nerf_method_without_a_train_input_is_refused_at_load(project):
    project.stages(PILE + """
[stages.clear]
kind = "declutter"
inputs = ["pile"]
method = "vanilla"
""")
    code, _, err = project.cli("status")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "stages.clear" in err and "inputs" in err and "train stage" in err


def test_the_pile_takes_the_lifted_object_away_and_settles_the_rest(tmp_path):
    """After a trial, the lifted object leaves the world; one pushed off the workspace is lost."""
    import trimesh

    from pipeline.declutter.pile import Pile
    from pipeline.scenes.objects import GLASS
    from pipeline.scenes.recorded import RecordedScene
    from pipeline.scenes.renderer import PlacedObject
    from pipeline.sim.hulls import write_convex_hulls
    from pipeline.sim.trial import TrialResult
    from pipeline.sim.world import SimConfig, World
    from pipeline.robots.yumi.urdf import write_urdf

    box = trimesh.creation.box((0.04, 0.04, 0.04))
    box.apply_translation((0, 0, 0.02))
    objects, hulls = [], []
    for name, x in (("a", 0.0), ("b", 0.1), ("c", 0.5)):
        pose = np.eye(4)
        pose[0, 3] = x
        objects.append(PlacedObject(name, box, pose, GLASS, 0.1))
        hulls.append(write_convex_hulls(tmp_path / f"{name}.obj", box))
    scene = RecordedScene(objects, hulls, [0.6] * 3, [], {}, 0.6)
    pile = Pile.of(scene, workspace=0.3)
    sim_objects = pile.sim_objects()
    with World(sim_objects, 0.6, write_urdf(tmp_path / "yumi.urdf"), SimConfig()) as world:
        taken = pile.after_trial(sim_objects, world, TrialResult("lifted", held="a"))
    assert taken == "a"
    assert sorted(pile.poses) == ["b"] and pile.lost == ["c"]
    assert np.allclose(pile.poses["b"][:3, 3], [0.1, 0.0, 0.0], atol=2e-3)
    assert [o.name for o in pile.placed()] == ["b"]


def test_the_report_sums_rounds_as_vgn_and_sets_warm_against_scratch_on_shared_piles():
    from pipeline.stages.declutter_report import _per_object, _totals, _warm_against_scratch

    def round_(pile, warm, cleared, grasps, lifted, training):
        steps = [{"removed": f"0{k}_glass{k}"} for k in range(cleared)] + [{"removed": None}]
        return {"method": "threshold", "warm_start": warm, "pile": pile, "objects": 5, "grasps": grasps,
                "lifted": lifted, "cleared": cleared, "lost": 0, "steps": steps,
                "object_names": [f"0{k}_glass{k}" for k in range(5)],
                "seconds": [{"training": training, "capture": 10.0}] * len(steps)}

    rounds = [round_("p0", True, 4, 5, 4, 30.0), round_("p1", True, 5, 5, 5, 30.0), round_("p0", False, 5, 6, 5, 300.0)]
    t = _totals(rounds[:2])
    assert t["grasp_success_rate"] == 9 / 10 and t["declutter_rate"] == 9 / 10 and t["steps"] == 11
    assert t["seconds_per_step"]["capture"] == 10.0 and t["training_seconds"] == 330.0
    (c,) = _warm_against_scratch(rounds)
    assert c["piles"] == 1 and c["declutter_rate_warm"] == 0.8 and c["declutter_rate_scratch"] == 1.0
    assert c["training_ratio"] == pytest.approx(150.0 / 1800.0)
    counts = _per_object({("threshold", "packed"): rounds[:2]})[("threshold", "packed")]
    assert counts["glass0"] == (2, 2) and counts["glass4"] == (1, 2)
