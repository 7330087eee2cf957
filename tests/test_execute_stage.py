"""The execute stage end to end: a singulated glass bottle from the scene stage, grasps planned
on its true depth and on the structured-light sensor's, executed by the YuMi; and its refusals
of bad input."""

import json

import pytest

from bottle_scene import BOTTLE_SCENE

STAGES = BOTTLE_SCENE + """
[stages.truth]
kind = "grasp"
inputs = ["scene"]
policy = "rank"
candidates = 300

[stages.sensor]
kind = "grasp"
inputs = ["scene"]
policy = "rank"
candidates = 300
depth = "sensor"

[stages.execute]
kind = "execute"
inputs = ["scene", "truth", "sensor"]
top = 3
"""

BROKEN_GRASPS = '''
from dataclasses import dataclass

from pipeline.engine.artifacts import Artifact, Outputs, read_json


@dataclass
class Params:
    pass


OUTPUTS = Outputs(grasps=Artifact("grasps.json", "grasps of a user's own planner", read=read_json))


def run(ctx, p):
    (ctx.out / "grasps.json").write_text('{"grasps": [{"centre": [0, 0, 0.05], "closing_axis": [0, 1, 0]}]}')
'''


@pytest.mark.slow
def test_planned_grasps_on_true_depth_lift_the_bottle(project):
    project.stages(STAGES)
    code, _, err = project.cli("run")  # with the Rerun recording, as a user runs it
    assert code == 0, err
    out = project.root / "outputs" / "t" / "execute"
    trials = json.loads((out / "trials.json").read_text())["trials"]
    summary = json.loads((out / "summary.json").read_text())["methods"]
    truth = [t for t in trials if t["method"] == "truth"]
    assert len(truth) == 3 and [t["rank"] for t in truth] == [0, 1, 2]
    assert all(t["outcome"] in ("lifted", "slipped", "missed", "collided", "unreachable") for t in trials)
    assert sum(t["outcome"] == "lifted" for t in truth) >= 2, [(t["outcome"], t["detail"]) for t in truth]
    lifted = [t for t in truth if t["outcome"] == "lifted"]
    assert all(t["target"] == t["held"] == "00_bottle" and t["lift_height"] >= 0.08 for t in lifted)
    assert summary["truth"]["trials"] == 3
    assert summary["truth"]["success_rate"] == summary["truth"]["per_object"]["00_bottle"]["success_rate"]
    # The sensor sees through the glass: fewer grasps, none better than the truth's.
    assert summary["sensor"]["trials"] <= 3
    assert (summary["sensor"]["success_rate"] or 0.0) <= summary["truth"]["success_rate"]
    assert (out / "robot" / "yumi.urdf").is_file()
    assert (project.root / "outputs" / "t.rrd").stat().st_size > 0

    # The trials ran in two processes (3 or more trials, two cores or more); in one they give the
    # same records.
    project.stages(STAGES.replace("top = 3", "top = 3\nworkers = 1"))
    code, _, err = project.cli("run")
    assert code == 0, err
    assert json.loads((out / "trials.json").read_text())["trials"] == trials


@pytest.mark.slow
def test_inputs_without_a_scene_or_grasps_are_refused(project):
    # Refused when the stages file loads, before anything runs.
    project.stages(STAGES.replace('inputs = ["scene", "truth", "sensor"]', 'inputs = ["truth"]'))
    code, _, err = project.cli("status")
    assert code == 2 and "[stages.execute] inputs: expected the scene stage among the inputs" in err, err
    project.stages(STAGES.replace('inputs = ["scene", "truth", "sensor"]', 'inputs = ["scene"]'))
    code, _, err = project.cli("status")
    assert code == 2 and "expected at least one grasp stage among the inputs; got scene (scene)" in err, err
    project.stages(STAGES.replace("top = 3", "top = 3\nrepeats = 0"))
    code, _, err = project.cli("run", "--rerun", "off")
    assert code != 0 and "repeats" in err and "Traceback" not in err
    # A grasps file from elsewhere with a grasp that lacks its approach.
    project.write("kinds/broken_grasps.py", BROKEN_GRASPS)
    project.stages(STAGES.replace('inputs = ["scene", "truth", "sensor"]', 'inputs = ["scene", "mine"]')
                   + '\n[stages.mine]\nkind = "kinds.broken_grasps"\n')
    code, _, err = project.cli("run", "--rerun", "off")
    assert code != 0 and "grasp 0 needs" in err and "Traceback" not in err
