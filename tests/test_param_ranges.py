"""Every stage parameter's allowed range is checked when the stages file loads: the kinds' own
defaults pass their checks, out-of-range values are refused with the dotted key, and the CLI
refuses them (exit 2, one line naming file, line, table and key) before any stage runs."""

import json
import math

import pytest

from pipeline.engine import graph, params as P


def _table(value):
    """A params instance's JSON as a TOML-like table: None (an unset optional) is left out."""
    if isinstance(value, dict):
        return {k: _table(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_table(v) for v in value]
    return value


@pytest.mark.parametrize("kind", graph.known_kinds())
def test_the_defaults_pass_their_own_checks(kind, tmp_path):
    cls = graph.load_kind(kind).Params
    built = P.build(cls, _table(P.to_json(cls())), tmp_path)
    assert P.to_json(built) == P.to_json(cls())


OUT_OF_RANGE = [
    # train
    ("train", {"iterations": 0}, "iterations"),
    ("train", {"iterations": -5}, "iterations"),
    ("train", {"iterations": 10**12}, "iterations"),
    ("train", {"occupancy_threshold": math.nan}, "occupancy_threshold"),
    ("train", {"occupancy_threshold": -1.0}, "occupancy_threshold"),
    ("train", {"distortion": -0.1}, "distortion"),
    ("train", {"target_samples": 0}, "target_samples"),
    ("train", {"target_samples": 1 << 40}, "target_samples"),
    ("train", {"log2_table": 40}, "log2_table"),
    ("train", {"levels": 0}, "levels"),
    ("train", {"hidden": 100_000}, "hidden"),
    ("train", {"max_resolution": 1 << 30}, "max_resolution"),
    ("train", {"base_resolution": 2048}, "base_resolution"),  # above the default finest, 1024
    ("train", {"base_resolution": 64, "max_resolution": 32}, "base_resolution"),
    ("train", {"step_size": 0.0}, "step_size"),
    ("train", {"lr": 0.0}, "lr"),
    ("train", {"lr": -0.01}, "lr"),
    ("train", {"checkpoints": [100, 0]}, "checkpoints[1]"),
    ("train", {"preview_every": -1}, "preview_every"),
    ("train", {"pose_delay": 1.5}, "pose_delay"),
    ("train", {"pose_pivot": -0.5}, "pose_pivot"),
    ("train", {"pose_lr": 0.0}, "pose_lr"),
    ("train", {"align_test_steps": -1}, "align_test_steps"),
    ("train", {"refine_focal": True}, "refine_focal"),  # without refine_poses
    # depth
    ("depth", {"step": 0.003}, "step"),
    ("depth", {"step": 0.0}, "step"),
    ("depth", {"step": -0.001}, "step"),
    ("depth", {"threshold": -1.0}, "threshold"),
    ("depth", {"threshold": 0.0}, "threshold"),
    ("depth", {"refine": 31}, "refine"),
    ("depth", {"min_opacity": 0.0}, "min_opacity"),
    ("depth", {"checkpoint": -1}, "checkpoint"),
    ("depth", {"methods": ["threshold", "expected"]}, "methods[1]"),
    ("depth", {"methods": []}, "methods"),
    ("depth", {"camera": {"width": 0}}, "camera.width"),
    ("depth", {"camera": {"height": 0}}, "camera.height"),
    ("depth", {"camera": {"width": 100_000}}, "camera.width"),
    ("depth", {"camera": {"fx": 0.0}}, "camera.fx"),
    ("depth", {"camera": {"eye": [0.0, 0.7]}}, "camera.eye"),
    ("depth", {"camera": {"eye": [0.0, 0.0, 0.0]}}, "camera.target"),
    ("depth", {"camera": {"cx": 600.0}}, "camera.cx"),
    # scene
    ("scene", {"cameras": {"width": 0}}, "cameras.width"),
    ("scene", {"cameras": {"height": 0}}, "cameras.height"),
    ("scene", {"cameras": {"width": 4}}, "cameras.width"),  # the renderer wants at least 8
    ("scene", {"cameras": {"height": 9000}}, "cameras.height"),
    ("scene", {"cameras": {"grid_n": 14}}, "cameras.grid_n"),
    ("scene", {"cameras": {"grid_n": 1}}, "cameras.grid_n"),
    ("scene", {"cameras": {"per_ring": [16, 16]}}, "cameras.per_ring"),
    ("scene", {"cameras": {"per_ring": [16, 0, 12, 4]}}, "cameras.per_ring[1]"),
    ("scene", {"cameras": {"elevations": [20.0, 40.0, 60.0, 100.0]}}, "cameras.elevations[3]"),
    ("scene", {"cameras": {"target": [0.0, 0.0]}}, "cameras.target"),
    ("scene", {"cameras": {"fov": 180.0}}, "cameras.fov"),
    ("scene", {"cameras": {"fx": -1.0}}, "cameras.fx"),
    ("scene", {"cameras": {"fy": 300.0}}, "cameras.fy"),  # fy without fx is ignored: refused
    ("scene", {"cameras": {"test_every": -1}}, "cameras.test_every"),
    ("scene", {"cameras": {"rig": "explicit"}}, "cameras.poses"),
    ("scene", {"cameras": {"poses": [{"eye": [0.5, 0.0, 0.4]}]}}, "cameras.poses[0]"),
    ("scene", {"cameras": {"poses": [{"eye": [0.5, 0.0], "target": [0.0, 0.0, 0.0]}]}}, "cameras.poses[0].eye"),
    ("scene", {"cameras": {"poses": [{"eye": [0.5, 0.0, 0.4], "target": [0.0, 0.0, 0.0], "look": [1.0]}]}},
     "cameras.poses[0].look"),
    ("scene", {"cameras": {"poses": [{"eye": [0.5, 0.0, 0.4], "target": [0.5, 0.0, 0.4]}]}},
     "cameras.poses[0].target"),
    ("scene", {"cameras": {"poses": [{"matrix": [1.0] * 16}]}}, "cameras.poses[0].matrix"),
    ("scene", {"cameras": {"poses": [{"matrix": [[2.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]}]}},
     "cameras.poses[0].matrix"),
    ("scene", {"cameras": {"poses": [{"matrix": [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, math.inf]]}]}},
     "cameras.poses[0].matrix[3][3]"),
    ("scene", {"layout_seed": -1}, "layout_seed"),
    ("scene", {"spp": 0}, "spp"),
    ("scene", {"test_spp": 10**6}, "test_spp"),
    ("scene", {"max_bounces": 0}, "max_bounces"),
    ("scene", {"light_samples": 10**5}, "light_samples"),
    ("scene", {"light_grid": 0}, "light_grid"),
    ("scene", {"light_grid": 1000}, "light_grid"),
    ("scene", {"exposure": 0.0}, "exposure"),
    ("scene", {"objects": []}, "objects"),
    ("scene", {"objects": [{"shape": "file"}]}, "objects[0].file"),
    ("scene", {"objects": [{"color": [0.5, 0.5]}]}, "objects[0].color"),
    ("scene", {"objects": [{"color": [0.5, 0.5, 2.0]}]}, "objects[0].color[2]"),
    ("scene", {"objects": [{"scale": 0.0}]}, "objects[0].scale"),
    ("scene", {"objects": [{"mass": -1.0}]}, "objects[0].mass"),
    ("scene", {"board_half": 0.5}, "board_half"),  # larger than the table (0.4)
    ("scene", {"board_marker": 0.2}, "board_marker"),
    ("scene", {"sensor": {"eye": [0.0, 0.0, 0.0]}}, "sensor.target"),
    ("scene", {"sensor": {"grazing_deg": 95.0}}, "sensor.grazing_deg"),
    ("scene", {"sensor": {"noise_sigma": -0.001}}, "sensor.noise_sigma"),
    # calibrate
    ("calibrate", {"fov": 0.0}, "fov"),
    ("calibrate", {"min_markers": 0}, "min_markers"),
    ("calibrate", {"min_views": 0}, "min_views"),
    ("calibrate", {"scale": -1.0}, "scale"),
    ("calibrate", {"test_every": -2}, "test_every"),
    ("calibrate", {"method": "colmap"}, "dataset"),
    # grasp and its library configs
    ("grasp", {"speckle_px": -1}, "speckle_px"),
    ("grasp", {"candidates": 0}, "candidates"),
    ("grasp", {"candidates": 10**9}, "candidates"),
    ("grasp", {"depth": ""}, "depth"),
    ("grasp", {"sampler": {"downsample": 0}}, "sampler.downsample"),
    ("grasp", {"sampler": {"max_edge_pixels": 10**7}}, "sampler.max_edge_pixels"),
    ("grasp", {"sampler": {"min_depth_offset": 0.06}}, "sampler.max_depth_offset"),
    ("grasp", {"sampler": {"gripper_width": 0.0}}, "sampler.gripper_width"),
    ("grasp", {"cem": {"refit_fraction": 0.0}}, "cem.refit_fraction"),
    ("grasp", {"cem": {"reg_covar": 0.0}}, "cem.reg_covar"),
    ("grasp", {"cem": {"iterations": 10**6}}, "cem.iterations"),
    ("grasp", {"quality": {"samples": 0}}, "quality.samples"),
    ("grasp", {"quality": {"sigma_rotation": -0.1}}, "quality.sigma_rotation"),
    ("grasp", {"collision": {"point_stride": 0}}, "collision.point_stride"),
    ("grasp", {"collision": {"geometry": {"palm_x": 0.0}}}, "collision.geometry.palm_x"),
    # execute and its library configs
    ("execute", {"repeats": 0}, "repeats"),
    ("execute", {"top": -1}, "top"),
    ("execute", {"log_every": 0}, "log_every"),
    ("execute", {"sim": {"time_step": 0.0}}, "sim.time_step"),
    ("execute", {"sim": {"gear_erp": 1.5}}, "sim.gear_erp"),
    ("execute", {"sim": {"robot_base": [0.0, 0.0]}}, "sim.robot_base"),
    ("execute", {"trial": {"approach_speed": 0.0}}, "trial.approach_speed"),
    ("execute", {"trial": {"hold_seconds": 1e9}}, "trial.hold_seconds"),
    ("execute", {"trial": {"success_height": 0.2}}, "trial.success_height"),
    ("execute", {"trial": {"waypoint_spacing": 0.0}}, "trial.waypoint_spacing"),
    ("execute", {"ik": {"refinements": 0}}, "ik.refinements"),
    ("execute", {"ik": {"restarts": -1}}, "ik.restarts"),
    # report
    ("report", {"paper_lifted": {"object=flask": {"threshold": "11/10"}}}, "paper_lifted.object=flask.threshold"),
    ("report", {"paper_lifted": {"object=flask": {"threshold": "nine of ten"}}}, "paper_lifted.object=flask.threshold"),
    ("report", {"paper_lifted": {"object=flask": {"threshold": "3/0"}}}, "paper_lifted.object=flask.threshold"),
    # declutter
    ("declutter", {"method": "phoxi"}, "method"),
    ("declutter", {"update_steps": 0}, "update_steps"),
    ("declutter", {"max_failures": 0}, "max_failures"),
    ("declutter", {"capture_seconds_per_view": 0.0}, "capture_seconds_per_view"),
    ("declutter", {"threshold": -15.0}, "threshold"),
    ("declutter", {"plan": {"candidates": 0}}, "plan.candidates"),
    ("declutter", {"trial": {"success_height": 0.5}}, "trial.success_height"),
    # declutter_report
    ("declutter_report", {"title": 3}, "title"),
    ("declutter_report", {"title": ["a"]}, "title"),
    ("declutter_report", {"title": {"a": 1}}, "title"),
]


@pytest.mark.parametrize("kind, table, key", OUT_OF_RANGE,
                         ids=[f"{kind}-{key}-{i}" for i, (kind, _, key) in enumerate(OUT_OF_RANGE)])
def test_out_of_range_values_are_refused_by_key(kind, table, key, tmp_path):
    with pytest.raises(P.ParamError) as e:
        P.build(graph.load_kind(kind).Params, table, tmp_path)
    assert e.value.key == key, e.value.message
    assert "expected" in e.value.message


@pytest.mark.parametrize("kind, table", [
    ("train", {"iterations": 1, "occupancy_threshold": 0.0, "checkpoints": [1]}),
    ("train", {"iterations": 10_000_000, "log2_table": 24, "levels": 32, "hidden": 256}),
    ("depth", {"step": 0.002, "refine": 0, "min_opacity": 1.0, "methods": ["median"]}),
    ("scene", {"cameras": {"rig": "grid", "grid_n": 13, "elevations": [], "per_ring": []}}),
    ("scene", {"cameras": {"fx": 300.0, "fy": 0.0, "cx": 0.0, "test_every": 0}, "layout_seed": 0}),
    ("scene", {"cameras": {"rig": "explicit", "poses": [
        {"eye": [0.5, 0.0, 0.4], "target": [0.0, 0.0, 0.0]},
        {"eye": [0.0, 0.0, 0.7], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0]},
        {"matrix": [[1.0, 0, 0, 0.1], [0, 1.0, 0, 0.0], [0, 0, 1.0, 0.6], [0, 0, 0, 1.0]]}]}}),
    ("scene", {"object": "flask", "objects": []}),
    ("grasp", {"speckle_px": 0, "sampler": {"min_depth_offset": 0.05, "max_depth_offset": 0.05}}),
    ("execute", {"top": 0, "ik": {"restarts": 0}, "trial": {"success_height": 0.1}}),
    ("report", {"paper_lifted": {"object=flask": {"threshold": "0/10", "sensor": "10/10"}}}),
])
def test_edge_values_at_the_bounds_are_accepted(kind, table, tmp_path):
    P.build(graph.load_kind(kind).Params, table, tmp_path)


SCENE = """
[pipeline]
name = "t"
device = "cpu"

[stages.scene]
kind = "scene"
[stages.scene.cameras]
width = 64
height = 48
"""


def _refused(project, text: str, needle: str, command: str = "status") -> str:
    project.stages(text)
    line = next(i for i, l in enumerate(text.lstrip().splitlines(), 1) if l.startswith(needle))
    code, out, err = project.cli(command)
    lines = err.strip().splitlines()
    assert code == 2, (out, err)
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    assert not (project.root / "outputs").exists()
    return lines[0], line


def test_a_train_stage_of_zero_iterations_is_refused_at_load(project):
    text = SCENE + '\n[stages.train]\nkind = "train"\ninputs = ["scene"]\niterations = 0\n'
    err, line = _refused(project, text, "iterations")
    assert f"stages.toml:{line}: [stages.train] iterations: expected integer in [1, 10000000], got integer 0" in err


def test_run_refuses_a_depth_step_above_its_maximum_before_any_stage_runs(project):
    text = (SCENE + '\n[stages.train]\nkind = "train"\ninputs = ["scene"]\n'
            '\n[stages.depth]\nkind = "depth"\ninputs = ["train", "scene"]\nstep = 0.005\n')
    err, line = _refused(project, text, "step", command="run")
    assert f"stages.toml:{line}: [stages.depth] step: expected number in (0, 0.002]" in err


def test_a_camera_of_zero_width_is_refused_in_its_sub_table(project):
    err, line = _refused(project, SCENE.replace("width = 64", "width = 0"), "width")
    assert f"stages.toml:{line}: [stages.scene.cameras] width: expected integer in [8, 8192]" in err


def test_a_huge_iteration_count_in_a_matrix_is_refused(project):
    text = SCENE + '\n[stages.train]\nkind = "train"\ninputs = ["scene"]\nmatrix = { iterations = [100, 100000000000] }\n'
    err, line = _refused(project, text, "matrix")
    assert f"stages.toml:{line}: [stages.train] matrix.iterations: expected integer in [1, 10000000]" in err


def test_a_ring_count_that_does_not_match_the_elevations_is_refused(project):
    err, _ = _refused(project, SCENE + "per_ring = [8, 8]\n", "per_ring")
    assert "[stages.scene.cameras] per_ring: expected one camera count per elevation (4), got 2" in err



@pytest.mark.parametrize("occupancy, matrix, needle", [
    (20.0, "", "threshold: expected m above the occupancy_threshold = 20 of train stage train"),
    (5.0, "matrix = { threshold = [1.0, 15.0] }\n",
     "matrix.threshold: expected m above the occupancy_threshold = 5 of train stage train"),
])
def test_a_depth_threshold_at_or_under_its_trainings_occupancy_threshold_is_refused_at_load(project, occupancy,
                                                                                         matrix, needle):
    text = (SCENE + f'\n[stages.train]\nkind = "train"\ninputs = ["scene"]\noccupancy_threshold = {occupancy}\n'
            f'\n[stages.depth]\nkind = "depth"\ninputs = ["train", "scene"]\n{matrix}')
    err, _ = _refused(project, text, "[stages.depth]", command="run")
    assert "[stages.depth] " + needle in err, err


def _toml(value) -> str:
    """A parsed TOML value written back (the few shapes OUT_OF_RANGE uses)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return {math.inf: "inf", -math.inf: "-inf"}.get(value, "nan" if math.isnan(value) else repr(value))
    if isinstance(value, (int, str)):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return "{ " + ", ".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in value.items()) + " }"


BY_KIND: dict[str, list] = {}
for case in OUT_OF_RANGE:
    if len(BY_KIND.setdefault(case[0], [])) < 3:
        BY_KIND[case[0]].append(case[1:])


@pytest.mark.parametrize("kind, table, key", [(k, t, key) for k, cases in BY_KIND.items() for t, key in cases],
                         ids=[f"{k}-{key}-{i}" for k, cases in BY_KIND.items() for i, (_, key) in enumerate(cases)])
def test_the_cli_refuses_three_bad_values_of_every_kind_at_load(project, kind, table, key):
    """Each value out of its range: `pipeline status` and `pipeline run` exit 2 with one line
    naming the file, table and key, before anything runs."""
    text = '[pipeline]\nname = "t"\n\n[stages.x]\nkind = "%s"\n' % kind + "".join(
        f"{k} = {_toml(v)}\n" for k, v in table.items())
    for command in ("status", "run"):
        project.stages(text)
        code, out, err = project.cli(command)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: stages.toml:"), (out, err)
        head = key.split(".")[0].split("[")[0]
        assert "[stages.x" in lines[0] and head in lines[0], lines[0]
        assert not (project.root / "outputs").exists()
