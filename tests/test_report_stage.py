"""The report stage at the end of a tiny whole pipeline: scene -> train -> depth -> grasps ->
trials -> report.md with its tables and pictures; a second run has nothing to do."""

import json

import cv2
import pytest

from test_depth_stage import STAGES as DEPTH_STAGES


def _entry(name, kind, folder, metrics, manifest):
    """A report entry for a stage of `kind` whose artifacts lie in `folder`."""
    from pipeline.engine.artifacts import Input, outputs_of
    from pipeline.stages.report import Entry

    return Entry(name, kind, Input(name, kind, folder, manifest.get("labels", {}),
                                   outputs_of(f"pipeline.stages.{kind}")), metrics, manifest)

STAGES = DEPTH_STAGES + """
[stages.grasp_threshold]
kind = "grasp"
inputs = ["depth"]
depth = "threshold"

[stages.grasp_truth]
kind = "grasp"
inputs = ["scene"]

[stages.execute]
kind = "execute"
inputs = ["scene", "grasp_threshold", "grasp_truth"]
top = 2

[stages.report]
kind = "report"
inputs = ["scene", "train", "depth", "grasp_threshold", "grasp_truth", "execute"]
"""


@pytest.mark.slow
def test_report_gathers_the_pipeline(project):
    project.stages(STAGES)
    code, _, err = project.cli("run")
    assert code == 0, err
    out = project.root / "outputs" / "t"
    art = out / "report"
    text = (art / "report.md").read_text()
    summary = json.loads((out / "execute" / "summary.json").read_text())
    truth = summary["methods"]["grasp_truth"]
    assert truth["trials"] == 2
    # the success table row of each method, as the trials counted it
    assert f"| grasp_truth | {truth['lifted']}/2 |" in text
    assert "| grasp_threshold |" in text
    for heading in ("## Grasp success", "## Depth of the glass", "## The NeRF", "## The scene", "## Stage times"):
        assert heading in text
    for picture in ("success.png", "depth.png", "depth_errors.png", "depth_metrics.png", "loss.png", "scene.png"):
        assert f"]({picture})" in text and cv2.imread(str(art / picture)) is not None, picture
    # the depth picture: sensor, vanilla, threshold, median and the truth side by side
    assert cv2.imread(str(art / "depth.png")).shape[1] == 5 * 320
    depth = json.loads((out / "depth" / "metrics.json").read_text())
    for method, m in depth["methods"].items():  # each depth row shows its own numbers
        row = next(line for line in text.splitlines() if line.startswith(f"| {method} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[3] == f"{100 * m['hole_fraction_transparent']:.1f} %"
        assert cells[4] == f"{100 * m['see_through_fraction_transparent']:.1f} %"
    for stage in ("scene", "train", "depth", "grasp_threshold", "grasp_truth", "execute"):
        assert f"| {stage} |" in text.split("## Stage times")[1]
    metrics = json.loads((art / "metrics.json").read_text())
    assert metrics["success_rate"]["grasp_truth"] == truth["success_rate"]
    from rerun.chunk import RrdReader

    summary_rrd = RrdReader(out.parent / "t.rrd").stream().collect().summary()
    entities = {line.split()[0] for line in summary_rrd.splitlines()}
    assert {"/report/report", "/report/pictures/depth", "/report/pictures/success"} <= entities

    code, stdout, err = project.cli("run", "--rerun", "off")
    assert code == 0 and "nothing to do" in stdout + err


def test_report_needs_inputs(project):
    project.stages('[pipeline]\nname = "t"\n\n[stages.report]\nkind = "report"\n')
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 2 and "report: needs input stages" in err and "Traceback" not in err


@pytest.mark.slow
def test_report_of_a_sweep_has_grids_and_a_picture_per_instance(project):
    project.stages(DEPTH_STAGES.replace('inputs = ["train", "scene"]',
                                        'inputs = ["train", "scene"]\nmatrix = { threshold = [10.0, 15.0] }') + """
[stages.grasp]
kind = "grasp"
inputs = ["depth"]
foreach = "depth"
depth = "threshold"

[stages.execute]
kind = "execute"
inputs = ["scene", "grasp"]
foreach = "grasp"
top = 1

[stages.report]
kind = "report"
inputs = ["execute", "depth"]
""")
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    art = project.root / "outputs" / "t" / "report"
    text = (art / "report.md").read_text()
    grid = text.split("## Grasps lifted, per instance and depth method")[1].split("##")[0]
    assert "| threshold=15.0 |" in grid and "| threshold=10.0 |" in grid and "| all |" in grid
    depth_grid = text.split("## Depth on the glass, per instance and method")[1].split("##")[0]
    assert "| threshold=15.0 | threshold |" in depth_grid and "| threshold=10.0 | threshold |" in depth_grid
    assert depth_grid.count("| sensor |") == 1
    for picture in ("depth_threshold-15.0.png", "depth_threshold-10.0.png", "success_threshold-15.0.png",
                    "success_threshold-10.0.png"):
        assert f"]({picture})" in text and (art / picture).is_file(), picture
    assert set(json.loads((art / "metrics.json").read_text())["grid"]) == {"threshold=15.0", "threshold=10.0"}
    # m is a number: success against it, if any grasp was tried
    tried = any(json.loads((project.root / "outputs" / "t" / f"execute@threshold={m}" / "summary.json").read_text())
                ["methods"][f"grasp@threshold={m}"]["trials"] for m in ("15.0", "10.0"))
    assert ("](success_sweep.png)" in text) == tried and (art / "success_sweep.png").is_file() == tried


def test_train_grid_has_a_row_per_nerf(tmp_path):
    from pipeline.stages.report import Entry, _train_grid

    entries = [_entry(f"train@lights={k}", "train", tmp_path, {"psnr_test": v, "ssim_test": 0.9, "psnr_train": v + 1,
                     "expected_depth_error_opaque_median_mm": 0.4},
                     {"labels": {"lights": k}, "timings": {"training": 250.0}})  # the time: in the manifest
               for k, v in (("single", 24.5), ("array", 26.75))]
    entries.append(_entry("train@lights=none", "train", tmp_path, {"psnr_train": 30.0, "test_views": 0},
                         {"labels": {"lights": "none"}}))
    summary = {}
    text = "\n".join(_train_grid(entries, summary))
    assert "| lights=single | 24.50 dB | 0.900 | 25.50 dB | 0.4 mm | 250 s |" in text
    assert "| lights=array | 26.75 dB |" in text
    assert "| lights=none | no held-out views | no held-out views | 30.00 dB | - | - |" in text
    assert set(summary["train_grid"]) == {"lights=single", "lights=array", "lights=none"}


def test_the_nerf_section_shows_the_pose_errors_before_and_after_refinement(tmp_path):
    from pipeline.stages.report import Entry, _train

    def errors(rot, mm):
        return {"rotation_deg_median": rot, "rotation_deg_max": 2 * rot, "translation_mm_median": mm,
                "translation_mm_max": 2 * mm}

    metrics = {"psnr_test": 26.8, "psnr_test_given_poses": 25.28, "psnr_train": 28.0,
               "pose_refinement": {"moved": errors(0.097, 1.32), "error_before": errors(0.145, 1.85),
                                   "error_after": errors(0.103, 1.33), "focal_scale": 0.9905,
                                   "error_after_similarity": dict(errors(0.068, 0.37), scale=0.99676)}}
    summary = {}
    text = "\n".join(_train(None, _entry("train", "train", tmp_path, metrics, {}), summary))
    assert "| training pose error against the truth, as given | 0.145 degrees, 1.85 mm (max 0.290, 3.70) |" in text
    assert "| training pose error against the truth, refined | 0.103 degrees, 1.33 mm (max 0.206, 2.66) |" in text
    assert "| focal lengths refined by | -0.95 % |" in text
    assert ("| refined, after the similarity that best maps them onto the truth (scale 0.9968) | 0.068 degrees, "
            "0.37 mm (max 0.136, 0.74) |") in text
    assert "25.28 dB" in text
    assert summary["pose_refinement"]["error_after"]["translation_mm_median"] == 1.33


def test_the_nerf_section_lists_the_views_the_field_placed_and_those_it_did_not(tmp_path):
    from pipeline.stages.report import Entry, _train

    def errors(rot, mm):
        return {"rotation_deg_median": rot, "rotation_deg_max": 2 * rot, "translation_mm_median": mm,
                "translation_mm_max": 2 * mm}

    views = [{"file": "images/0040.png", "placed": True, "psnr": 25.1},
             {"file": "images/0041.png", "placed": False, "psnr": 14.2,
              "reason": "its best fit scores 14.2 dB, under the 23.9 dB of the views whose poses are known less 3 dB"}]
    metrics = {"psnr_test": 26.8, "pose_refinement": {
        "moved": errors(0.097, 1.32), "error_after_with_placed": errors(0.061, 0.65), "views_placed": 41,
        "views_to_place": 42, "unplaced": {"given": 2, "placed": 1, "views": views}}}
    text = "\n".join(_train(None, _entry("train", "train", tmp_path, metrics, {}), {}))
    assert ("| views the calibration left out, placed by the field | 1 of 2; not placed: 0041.png (its best fit "
            "scores 14.2 dB") in text
    assert ("| training pose error against the truth, refined, with the views the field placed (41 of the 42 "
            "calibrate handed on) | 0.061 degrees, 0.65 mm (max 0.122, 1.30) |") in text


def test_a_best_grasp_without_contacts_is_reported_without_its_missing_scores(tmp_path):
    """A depth whose candidates found no contacts has a best grasp whose Ferrari-Canny and
    gravity scores are null in the grasp stage's metrics."""
    from pipeline.stages.report import Entry, _grasps

    metrics = {"candidates": 64, "collision_free": 3, "best_quality": 0.0, "best_robust_ferrari_canny": None,
               "best_gravity_resistance": None}
    text = "\n".join(_grasps(None, _entry("grasp_threshold", "grasp", tmp_path, metrics, {}), {}))
    assert ("3 of 64 candidates collision-free; the best has quality 0.00 (robust Ferrari-Canny -, gravity "
            "resistance -)") in text


def test_success_grid_sets_the_papers_numbers_beside_ours_with_a_verdict_each(tmp_path):
    from pipeline.stages.report import Entry, _success_grid

    ours = {"bottle": {"threshold": (10, 10), "sensor": (0, 0)}, "lion": {"threshold": (7, 10), "sensor": (0, 0)}}
    entries = []
    for obj, methods in ours.items():
        folder = tmp_path / obj
        folder.mkdir()
        (folder / "summary.json").write_text(json.dumps({"methods": {
            f"grasp_{m}@object={obj}": {"lifted": a, "trials": b, "success_rate": a / b if b else None, "depth": m}
            for m, (a, b) in methods.items()}}))
        entries.append(_entry(f"execute@object={obj}", "execute", folder, {}, {"labels": {"object": obj}}))
    paper = {"object=bottle": {"threshold": "10/10", "sensor": "0/10"},
             "object=lion": {"threshold": "10/10", "sensor": "0/10"}}
    summary = {"paper": "Table 1"}
    text = "\n".join(_success_grid(None, entries, summary, paper))
    assert "| instance | threshold | threshold (paper) | sensor | sensor (paper) |" in text
    assert "| object=bottle | 10/10 | 10/10 | no grasp | 0/10 |" in text
    assert "| all | 17/20 | 20/20 | 0/0 | 0/20 |" in text
    assert "- object=lion, threshold: 7/10 against the paper's 10/10: does not agree." in text
    assert "- object=bottle, sensor: no grasp against the paper's 0/10: agrees." in text
    assert "3 of 4 agree." in text and summary["against_paper"]["object=lion, threshold"] is False
    from pipeline.engine.errors import UserError

    for typo, what in (({"object=botle": {"threshold": "10/10"}}, "instance 'object=botle'"),
                       ({"object=bottle": {"treshold": "10/10"}}, "method 'treshold'"),
                       ({"object=bottle": {"threshold": "ten"}}, "'ten'")):
        with pytest.raises(UserError, match=what):
            _success_grid(None, entries, {"paper": "Table 1"}, typo)


def test_a_paper_number_that_is_not_a_fraction_is_refused(tmp_path):
    from pipeline.engine.errors import UserError
    from pipeline.stages.report import _parse_fraction

    assert _parse_fraction("9/10") == (9, 10)
    for bad in ("90 %", "11/10", "3/0"):
        with pytest.raises(UserError, match="paper_lifted"):
            _parse_fraction(bad)
