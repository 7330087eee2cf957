"""The report: what the pipeline's stages found, at a glance, in report.md with its pictures.

Reads every input stage's metrics.json and manifest (.pipeline.json: its kind, seconds and
timings) and, by kind, the files worth showing: the YuMi's grasp success per method (execute),
the depth methods side by side with their errors against the truth (depth), the NeRF's quality
and loss curve (train), the grasps planned (grasp), the pose errors (calibrate) and the scene.
Writes report.md, its PNGs (plots by matplotlib, pictures copied from the stages), and
metrics.json with the headline numbers; Rerun gets the same document and pictures.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.engine.artifacts import Artifact, Input, Outputs, read_json
from pipeline.engine.cache import MANIFEST
from pipeline.engine.errors import UserError
from pipeline.engine.params import ParamError

PAPER = ("Dex-NeRF (Ichnowski et al., CoRL 2021), Table 1, six transparent objects, 10 grasps each on "
         "a physical YuMi: Dex-NeRF threshold depth 9-10/10 per object, the PhoXi depth camera 0/10 "
         "(its depth misses the glass).")


@dataclass
class Params:
    title: str = "Dex-NeRF pipeline report"
    """The report's heading."""
    paper: str = ""
    """What the paper found for this experiment, stated beside our numbers (unset: its Table 1)."""
    paper_lifted: dict[str, dict[str, str]] = field(default_factory=dict)
    """The paper's grasps lifted per instance and method, "lifted/trials" (`"object=flask" =
    { threshold = "9/10" }`): set beside ours in the success grid, each with a verdict."""

    def check_params(self) -> None:
        # The instances and methods named are known only once the inputs have run; the numbers now.
        for row, methods in self.paper_lifted.items():
            for column, text in methods.items():
                key = f"paper_lifted.{row}.{column}"
                try:
                    lifted, trials = (int(x) for x in text.split("/"))
                except ValueError:
                    raise ParamError(key, f"expected 'lifted/trials' (as '9/10'), got {text!r}") from None
                if not 0 <= lifted <= trials or trials == 0:
                    raise ParamError(key, f"expected 0 <= lifted <= trials and trials > 0, got {text!r}")


OUTPUTS = Outputs(
    report=Artifact("report.md", "the report, with its pictures beside it"),
    metrics=Artifact("metrics.json", "the headline numbers", read=read_json),
)


@dataclass
class Entry:
    name: str
    kind: str
    input: Input
    """The stage's artifacts, read through its kind's declared outputs."""
    metrics: dict[str, Any]
    manifest: dict[str, Any]

    def has(self, artifact: str, **fields) -> bool:
        return self.input.has(artifact, **fields)

    def path(self, artifact: str, **fields) -> Path:
        return self.input.path(artifact, **fields)

    def read(self, artifact: str, default: Any) -> Any:
        """The artifact read by its kind's reader, or `default` where the kind has none."""
        return self.input.read(artifact) if self.input.has(artifact) else default


def run(ctx, p: Params) -> None:
    entries = _entries(ctx)
    if not entries:
        raise UserError("report: needs input stages to report on (list them in `inputs`)")
    lines = [f"# {p.title}", ""]
    summary: dict[str, Any] = {"paper": p.paper or PAPER}
    by_kind: dict[str, list[Entry]] = {}
    for e in entries:
        by_kind.setdefault(e.kind, []).append(e)
    if len(by_kind.get("execute", [])) > 1:
        lines += _success_grid(ctx, by_kind["execute"], summary, p.paper_lifted)
    if len(by_kind.get("depth", [])) > 1:
        lines += _depth_grid(by_kind["depth"], summary)
    if len(by_kind.get("train", [])) > 1:
        lines += _train_grid(by_kind["train"], summary)
    for kind, section in (("execute", _execute), ("depth", _depth), ("train", _train), ("grasp", _grasps),
                          ("calibrate", _calibrate), ("scene", _scene)):
        for e in by_kind.get(kind, []):
            lines += section(ctx, e, summary)
    lines += _timings(entries)
    text = "\n".join(lines).rstrip() + "\n"
    OUTPUTS.path(ctx.out, "report").write_text(text)
    ctx.log.document("report", text)
    ctx.write_metrics(summary)


def _entries(ctx) -> list[Entry]:
    out = []
    for inp in ctx.upstream():
        manifest = _read_json(inp.folder / MANIFEST)
        e = Entry(inp.name, inp.kind, inp, {}, manifest)
        e.metrics = e.read("metrics", {})
        out.append(e)
    return out


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _copy(ctx, e: Entry, artifact: str, name: str) -> str | None:
    """Copy a picture an input declares into the report (and show it in Rerun); its name there,
    or None if the stage wrote none."""
    if not e.has(artifact):
        return None
    src = e.path(artifact)
    if src != ctx.out / name:
        shutil.copyfile(src, ctx.out / name)
    _show(ctx, name)
    return name


def _show(ctx, name: str) -> None:
    import cv2

    img = cv2.imread(str(ctx.out / name))
    if img is not None:
        ctx.log.image(f"pictures/{Path(name).stem}", img[..., ::-1])


def _suffix(e: Entry) -> str:
    """'' for a stage without matrix values, else '_key-value_...' (picture names per instance)."""
    labels = e.manifest.get("labels", {})
    return "".join(f"_{k}-{v}" for k, v in labels.items()).replace("/", "-").replace(" ", "")


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    def cell(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)

    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows] + [""])


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def _mm(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} mm"


def _number(v: float | None, spec: str) -> str:
    """v formatted, or "-" where the metric is missing (a grasp with no contacts has no score)."""
    return "-" if v is None else format(v, spec)


# -- sections -------------------------------------------------------------------------------------

def _execute(ctx, e: Entry, summary: dict) -> list[str]:
    from pipeline.report.plots import success_bars

    doc = e.read("summary", {})
    methods = doc.get("methods", {})
    if not methods:
        return []
    column = _columns(methods)
    lines = [f"## Grasp success: the YuMi in simulation (`{e.name}`)", ""]
    rows, names, lifted, trials = [], [], [], []
    for method, m in methods.items():
        o = m.get("outcomes", {})
        rows.append([method, _fraction(m) if m.get("trials") else "no grasp", _pct(m.get("success_rate")),
                     m.get("grasps_planned"), ", ".join(f"{k} {v}" for k, v in o.items() if v) or "no trial"])
        names.append(column[method])
        lifted.append(int(m.get("lifted", 0)))
        trials.append(int(m.get("trials", 0)))
    lines += _table(["method", "lifted", "success", "grasps planned", "outcomes"], rows)
    picture = f"success{_suffix(e)}.png"
    success_bars(ctx.out / picture, names, lifted, trials)
    _show(ctx, picture)
    lines += [f"![grasp success per method]({picture})", ""]
    objects = sorted({obj for m in methods.values() for obj in m.get("per_object", {})})
    if objects:
        rows = [[obj] + [_fraction(methods[m].get("per_object", {}).get(obj)) for m in methods] for obj in objects]
        lines += ["Per object (lifted / trials on it):", ""] + _table(["object"] + list(methods), rows)
    lines += [f"Success: {doc.get('success', 'the object was lifted')}.", "", f"The paper: {summary['paper']}", ""]
    if summary["paper"] == PAPER:  # Table 1's comparison; an experiment states its own figure
        lines += _agreement(methods)
    summary["success_rate"] = {k: m.get("success_rate") for k, m in methods.items()}
    summary["lifted"] = {k: _fraction(m) for k, m in methods.items()}
    return lines


def _success_grid(ctx, entries: list[Entry], summary: dict, paper: dict[str, dict[str, str]]) -> list[str]:
    """One row per trials stage (a sweep's instance: an object, a threshold), one column per
    method: lifted / trials, as the paper's Table 1; the paper's own numbers (`paper`: instance ->
    method column -> "lifted/trials") in a column beside each method's, and a verdict for each."""
    rows, columns, grid = [], [], {}
    for e in entries:
        row = _instance(e)
        rows.append(row)
        methods = e.read("summary", {}).get("methods", {})
        column = _columns(methods)
        for method, m in methods.items():
            col = column[method]
            if col not in columns:
                columns.append(col)
            grid[row, col] = m
    for row, methods in paper.items():  # a misspelt instance or method would drop silently
        if row not in rows:
            raise UserError(f"report: paper_lifted names instance {row!r}, which no input has (instances: "
                            f"{', '.join(rows)})")
        for c, text in methods.items():
            if c not in columns:
                raise UserError(f"report: paper_lifted.{row!r} names method {c!r}, which no input has (methods: "
                                f"{', '.join(columns)})")
            _parse_fraction(text)
    quoted = [c for c in columns if any(c in paper.get(r, {}) for r in rows)]

    def ours(row, c):
        if (row, c) not in grid:
            return "-"
        return _fraction(grid[row, c]) if grid[row, c].get("trials") else "no grasp"

    header, table = ["instance"], []
    for c in columns:
        header += [c] + ([f"{c} (paper)"] if c in quoted else [])
    for row in rows:
        cells = [row]
        for c in columns:
            cells += [ours(row, c)] + ([paper.get(row, {}).get(c, "-")] if c in quoted else [])
        table.append(cells)
    totals = ["all"]
    for c in columns:
        cells = [grid[r, c] for r in rows if (r, c) in grid]
        totals.append(f"{sum(m.get('lifted', 0) for m in cells)}/{sum(m.get('trials', 0) for m in cells)}")
        if c in quoted:
            theirs = [_parse_fraction(paper[r][c]) for r in rows if c in paper.get(r, {})]
            totals.append(f"{sum(a for a, _ in theirs)}/{sum(b for _, b in theirs)}")
    summary["grid"] = {row: {c: _fraction(grid[row, c]) for c in columns if (row, c) in grid} for row in rows}
    lines = (["## Grasps lifted, per instance and depth method", ""]
             + _table(header, table + [totals]) + [f"The paper: {summary['paper']}", ""])
    if quoted:
        lines += _against_paper(rows, quoted, grid, paper, summary)
    return lines + _sweep_plot(ctx, entries, grid)


def _parse_fraction(text: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.split("/"))
    except ValueError:
        raise UserError(f"report: paper_lifted value {text!r} is not 'lifted/trials' (as '9/10')") from None
    if not 0 <= a <= b or b == 0:
        raise UserError(f"report: paper_lifted value {text!r}: expected 0 <= lifted <= trials, trials > 0")
    return a, b


def _against_paper(rows: list[str], columns: list[str], grid: dict, paper: dict, summary: dict) -> list[str]:
    """Each quoted cell, ours against the paper's: they agree when the success rates differ by
    at most 10 points (one grasp in ten), or when we plan no grasp where the paper lifted none."""
    lines, verdicts = ["### Against the paper", ""], {}
    for row in rows:
        for c in columns:
            if c not in paper.get(row, {}):
                continue
            a, b = _parse_fraction(paper[row][c])
            m = grid.get((row, c))
            if not m:
                continue
            if m.get("trials"):
                rate = m["lifted"] / m["trials"]
                agree, said = abs(rate - a / b) <= 0.1 + 1e-9, _fraction(m)
            else:
                agree, said = a == 0, "no grasp"
            verdicts[f"{row}, {c}"] = agree
            lines.append(f"- {row}, {c}: {said} against the paper's {a}/{b}: "
                         + ("agrees." if agree else "does not agree."))
    n = sum(verdicts.values())
    lines += ["", f"{n} of {len(verdicts)} agree.", ""]
    summary["against_paper"] = verdicts
    return lines


def _sweep_plot(ctx, entries: list[Entry], grid: dict[tuple[str, str], dict]) -> list[str]:
    """Success against a numeric swept parameter (training checkpoint, m, grid size), a line per
    method and other swept value; nothing when no parameter is numeric. `grid`: (instance,
    method column) -> that method's summary."""
    from pipeline.report.plots import sweep_lines

    labels = [e.manifest.get("labels", {}) for e in entries]
    numeric = [k for k in labels[0] if all(isinstance(lab.get(k), (int, float)) and not isinstance(lab.get(k), bool)
                                           for lab in labels)]
    if not numeric:
        return []
    x = max(numeric, key=lambda k: len({lab[k] for lab in labels}))
    series: dict[str, list[tuple[float, float]]] = {}
    for e, lab in zip(entries, labels):
        others = ", ".join(f"{k}={v}" for k, v in lab.items() if k != x)
        instance = _instance(e)
        for (row, col), m in grid.items():
            if row == instance and m.get("trials"):
                name = col + (f" ({others})" if others else "")
                series.setdefault(name, []).append((lab[x], m["lifted"] / m["trials"]))
    if not series:
        return []
    sweep_lines(ctx.out / "success_sweep.png", x, series, "grasps lifted (%)")
    _show(ctx, "success_sweep.png")
    return [f"![grasp success against {x}](success_sweep.png)", ""]


def _depth_grid(entries: list[Entry], summary: dict) -> list[str]:
    """One row per depth stage instance and method, scored on the glass (a threshold sweep's m
    side by side)."""
    rows = []
    for e in entries:
        label = _instance(e)
        for method, m in e.metrics.get("methods", {}).items():
            if "mean_abs_error_mm_transparent" not in m:
                continue
            row = [label, method, _mm(m["mean_abs_error_mm_transparent"]),
                   _mm(m["median_abs_error_mm_transparent"]), _pct(m["hole_fraction_transparent"]),
                   _pct(m["see_through_fraction_transparent"]), _pct(m["false_surface_fraction_transparent"]),
                   _mm(m["median_abs_error_mm_all"])]
            if method == "sensor" and any(r[1:] == row[1:] for r in rows):
                continue  # the same sensor depth in another instance (a sweep of m): once is enough
            rows.append(row)
    if not rows:
        return []
    summary["depth_grid"] = [dict(zip(["instance", "method", "mean", "median", "holes", "see_through",
                                       "false_surfaces", "all_median"], r)) for r in rows]
    return (["## Depth on the glass, per instance and method", ""]
            + _table(["instance", "method", "mean error", "median error", "holes", "sees through",
                      "false surface", "all pixels: median error"], rows))


def _train_grid(entries: list[Entry], summary: dict) -> list[str]:
    """One row per NeRF: held-out and training PSNR, opaque depth error, training time."""
    rows = []
    for e in entries:
        m = e.metrics
        label = _instance(e)
        seconds = _timing(e, "training")
        rows.append([label, _held_out(m, "psnr_test", "{:.2f} dB"), _held_out(m, "ssim_test", "{:.3f}"),
                     f"{m['psnr_train']:.2f} dB" if "psnr_train" in m else None,
                     _mm(m.get("expected_depth_error_opaque_median_mm")),
                     f"{seconds:.0f} s" if seconds is not None else None])
    summary["train_grid"] = {r[0]: {"psnr_test": r[1], "ssim_test": r[2], "psnr_train": r[3]} for r in rows}
    return (["## The NeRFs, per instance", ""]
            + _table(["instance", "held-out PSNR", "held-out SSIM", "training PSNR", "opaque depth error",
                      "training time"], rows))


def _held_out(m: dict, key: str, form: str) -> str | None:
    """A NeRF's held-out score, formatted; 'no held-out views' when it was trained on a dataset
    without test views (its metrics say test_views = 0), else None (not known)."""
    if isinstance(m.get(key), (int, float)):
        return form.format(m[key])
    return "no held-out views" if m.get("test_views") == 0 else None


def _timing(e: Entry, name: str) -> float | None:
    """One of the seconds (or rates) a stage timed, from its manifest's timings: wall-clock values
    stay out of the artifacts, so that they never defeat early cutoff."""
    value = (e.manifest.get("timings") or {}).get(name)
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _instance(e: Entry) -> str:
    """A sweep instance's row name: its matrix values ('object=flask'), else its stage name."""
    return ", ".join(f"{k}={v}" for k, v in e.manifest.get("labels", {}).items()) or e.name


def _columns(methods: dict[str, dict]) -> dict[str, str]:
    """Each method's column: the depth image its grasps were planned on ('threshold'), as the
    trials record it, or its grasp stage's table name where two share a depth or none is known."""
    from collections import Counter

    depth = {name: m.get("depth") or name.split("@")[0] for name, m in methods.items()}
    uses = Counter(depth.values())
    return {name: name.split("@")[0] if uses[d] > 1 else d for name, d in depth.items()}


def _fraction(m: dict | None) -> str:
    return "-" if not m else f"{m.get('lifted', 0)}/{m.get('trials', 0)}"


def _agreement(methods: dict) -> list[str]:
    """Where our numbers agree with the paper's and where they do not, said plainly."""
    def rate(key):
        for k, m in methods.items():
            if key in k:
                return m.get("success_rate"), m.get("trials", 0)
        return None, 0

    out = []
    thr, n_thr = rate("threshold")
    sensor, n_sensor = rate("sensor")
    vanilla, n_van = rate("vanilla")
    if n_thr:
        verdict = "agrees with" if thr >= 0.9 else "falls short of"
        out.append(f"- Threshold depth: {_pct(thr)} of {n_thr} trials, which {verdict} the paper's 90-100 %.")
    if any("sensor" in k for k in methods):
        said = ("no grasp could be planned on it (its depth has no surface on the glass)" if n_sensor == 0
                else f"{_pct(sensor)} of {n_sensor} trials")
        agree = "agrees with" if (n_sensor == 0 or (sensor or 0) <= 0.1) else "differs from"
        out.append(f"- Sensor depth: {said}, which {agree} the paper's 0 % for the PhoXi.")
    if n_van:
        out.append(f"- Vanilla NeRF depth: {_pct(vanilla)} of {n_van} trials (the paper shows its depth maps, "
                   "not its grasps: no number to compare).")
    return out + ([""] if out else [])


def _depth(ctx, e: Entry, summary: dict) -> list[str]:
    import cv2

    from pipeline.report.plots import depth_error_bars
    from pipeline.scenes.contact_sheet import contact_sheet

    lines = [f"## Depth of the glass (`{e.name}`)", ""]
    order = [m for m in ("sensor", "vanilla", "threshold", "median", "truth") if e.has("color", method=m)]
    labels = {"sensor": "sensor (PhoXi-like)", "vanilla": "NeRF expected depth", "median": "NeRF median depth",
              "threshold": f"Dex-NeRF threshold, m = {e.metrics.get('threshold_per_metre', '?')}/m",
              "truth": "ground truth"}
    images = [cv2.imread(str(e.path("color", method=m)))[..., ::-1] for m in order]
    if images:
        sheet = contact_sheet(images, [labels[m] for m in order], columns=len(images))
        cv2.imwrite(str(ctx.out / f"depth{_suffix(e)}.png"), sheet[..., ::-1])
        ctx.log.image("pictures/depth", sheet)
        errors = _copy(ctx, e, "comparison", f"depth_errors{_suffix(e)}.png")
        lines += [f"![depth methods side by side](depth{_suffix(e)}.png)", "",
                  "Near is red, far is blue, black is no depth."
                  + (f" Errors against the truth, per pixel: [{errors}]({errors})." if errors else ""), ""]
    methods = e.metrics.get("methods", {})
    known = ["sensor", "vanilla", "threshold", "median"]
    scored = sorted((m for m in methods if "mean_abs_error_mm_transparent" in methods[m]),
                    key=lambda m: known.index(m) if m in known else len(known))
    if scored:
        rows = [[m, _mm(methods[m]["mean_abs_error_mm_transparent"]),
                 _mm(methods[m]["median_abs_error_mm_transparent"]),
                 _pct(methods[m]["hole_fraction_transparent"]), _pct(methods[m]["see_through_fraction_transparent"]),
                 _pct(methods[m]["false_surface_fraction_transparent"]), _mm(methods[m]["median_abs_error_mm_all"])]
                for m in scored]
        lines += ["On the pixels whose first surface is glass "
                  f"({methods[scored[0]]['pixels_transparent']} pixels):", ""]
        lines += _table(["method", "mean error", "median error", "holes", "sees through (> 1 cm behind)",
                         "false surface (> 1 cm in front)", "all pixels: median error"], rows)
        picture = f"depth_metrics{_suffix(e)}.png"
        depth_error_bars(ctx.out / picture, scored,
                         [methods[m]["missing_fraction_transparent"] for m in scored],
                         [methods[m]["false_surface_fraction_transparent"] for m in scored],
                         [methods[m]["median_abs_error_mm_transparent"] for m in scored])
        _show(ctx, picture)
        lines += [f"![depth errors on the glass]({picture})", ""]
        summary["depth_glass_median_error_mm"] = {m: methods[m]["median_abs_error_mm_transparent"] for m in scored}
        summary["depth_glass_missing_fraction"] = {m: methods[m]["missing_fraction_transparent"] for m in scored}
    return lines


def _train(ctx, e: Entry, summary: dict) -> list[str]:
    from pipeline.report.plots import loss_curve

    m = e.metrics
    lines = [f"## The NeRF (`{e.name}`)", ""]
    seconds = _timing(e, "training")
    rate = m["samples_total"] / seconds if seconds and m.get("samples_total") else None
    rows = [["held-out PSNR", _held_out(m, "psnr_test", "{:.2f} dB")],
            ["held-out SSIM", _held_out(m, "ssim_test", "{:.3f}")],
            ["training PSNR (last steps)", f"{m['psnr_train']:.2f} dB" if "psnr_train" in m else None],
            ["expected depth on opaque surfaces, median error",
             _mm(m.get("expected_depth_error_opaque_median_mm"))],
            ["steps", m.get("iterations")], ["device", m.get("device")],
            ["training time", f"{seconds:.0f} s" if seconds is not None else None],
            ["samples per second", f"{rate / 1e3:.0f} k" if rate is not None else None]]
    health = m.get("health", {})
    if "floor_coverage" in health:
        rows.append(["the box's floor covered by the table", _pct(health["floor_coverage"])])
    if "psnr_test_spread_db" in health:
        rows.append(["held-out PSNR, median view less the worst", f"{health['psnr_test_spread_db']:.2f} dB"])
    poses = m.get("pose_refinement")
    if poses:
        rows += _pose_rows(poses, m)
        summary["pose_refinement"] = {k: poses[k] for k in ("error_before", "error_after", "focal_scale") if k in poses}
    stop = m.get("early_stop")
    if stop:
        rows.append(["early stop", f"at step {stop['stopped_at']} of {stop['iterations_asked']}" if stop["stopped_at"]
                     else f"not reached in {stop['iterations_asked']} steps"])
    lines += _table(["", ""], rows)
    for warning in health.get("warnings", []):
        lines += [f"**Warning:** {warning}.", ""]
    if m.get("loss_curve"):
        picture = f"loss{_suffix(e)}.png"
        loss_curve(ctx.out / picture, m["loss_curve"])
        _show(ctx, picture)
        lines += [f"![training loss]({picture})", ""]
    summary["psnr_test"] = m.get("psnr_test")
    summary["ssim_test"] = m.get("ssim_test")
    summary["train_warnings"] = health.get("warnings", [])
    return lines


def _pose_rows(poses: dict, m: dict) -> list[list]:
    """The rows of the train table for camera refinement in training: how far the training poses
    moved, their errors against the truth before and after, and the held-out views' alignment."""

    def errors(e: dict) -> str:
        return (f"{e['rotation_deg_median']:.3f} degrees, {e['translation_mm_median']:.2f} mm "
                f"(max {e['rotation_deg_max']:.3f}, {e['translation_mm_max']:.2f})")

    rows = [["training poses moved by refinement, median (max)", errors(poses["moved"])]]
    if "error_before" in poses:
        rows += [["training pose error against the truth, as given", errors(poses["error_before"])],
                 ["training pose error against the truth, refined", errors(poses["error_after"])]]
    if "error_after_similarity" in poses:
        e = poses["error_after_similarity"]
        rows.append(["refined, after the similarity that best maps them onto the truth (scale "
                     f"{e['scale']:.4f})", errors(e)])
    if "unplaced" in poses:
        left = poses["unplaced"]
        not_placed = [f"{Path(v['file']).name} ({v['reason']})" for v in left["views"] if not v["placed"]]
        rows.append(["views the calibration left out, placed by the field",
                     f"{left['placed']} of {left['given']}" + (f"; not placed: {'; '.join(not_placed)}" if not_placed
                                                                else "")])
    if "error_after_with_placed" in poses:
        rows.append([f"training pose error against the truth, refined, with the views the field placed "
                     f"({poses['views_placed']} of the {poses['views_to_place']} calibrate handed on)",
                     errors(poses["error_after_with_placed"])])
    if "focal_scale" in poses:
        rows.append(["focal lengths refined by", f"{100 * (poses['focal_scale'] - 1):+.2f} %"])
    if "psnr_test_given_poses" in m:
        rows.append(["held-out PSNR on the given poses (the held-out PSNR above: after aligning them to the field)",
                     f"{m['psnr_test_given_poses']:.2f} dB"])
    return rows


def _grasps(ctx, e: Entry, summary: dict) -> list[str]:
    m = e.metrics
    lines = [f"### Grasps planned on `{e.name}`", ""]
    if not m.get("candidates"):
        return lines + ["No grasp candidate: the depth image held no antipodal pair.", ""]
    lines += [f"{m.get('collision_free', 0)} of {m['candidates']} candidates collision-free; the best has quality "
              f"{_number(m.get('best_quality'), '.2f')} (robust Ferrari-Canny "
              f"{_number(m.get('best_robust_ferrari_canny'), '.4f')}, gravity resistance "
              f"{_number(m.get('best_gravity_resistance'), '.2f')}).", ""]
    name = _copy(ctx, e, "picture", f"grasps_{e.name.split('@')[0]}{_suffix(e)}.png")
    if name:
        lines += [f"![grasps on {e.name}]({name})", ""]
    return lines


def _calibrate(ctx, e: Entry, summary: dict) -> list[str]:
    m = e.metrics
    if "translation_error_mm_median" not in m:
        return [f"## Camera poses (`{e.name}`): {m.get('views', '?')} views, no ground truth to compare", ""]
    return [f"## Camera poses (`{e.name}`)", "",
            f"{m.get('views')} views calibrated ({m.get('rejected', 0)} rejected), reprojection RMS "
            f"{m.get('overall_rms_px', 0):.2f} px; against the true poses: position error median "
            f"{m['translation_error_mm_median']:.1f} mm (max {m['translation_error_mm_max']:.1f}), rotation "
            f"{m['rotation_error_deg_median']:.2f} degrees (max {m['rotation_error_deg_max']:.2f}).", ""]


def _scene(ctx, e: Entry, summary: dict) -> list[str]:
    m = e.metrics
    lines = [f"## The scene (`{e.name}`)", "",
             f"{', '.join(m.get('objects', []))}; {m.get('views', '?')} views ({m.get('train_views', '?')} training, "
             f"{m.get('test_views', '?')} held out) at {m.get('width', '?')} x {m.get('height', '?')}, "
             f"{m.get('spp', '?')} samples per pixel.", ""]
    name = _copy(ctx, e, "contact_sheet", f"scene{_suffix(e)}.png")
    if name:
        lines += ["![the scene's views and its sensor](scene.png)", ""]
    return lines


def _timings(entries: list[Entry]) -> list[str]:
    rows = [[e.name, e.kind, f"{e.manifest['seconds']:.1f}" if "seconds" in e.manifest else None,
             e.manifest.get("host")] for e in entries]
    total = sum(e.manifest.get("seconds", 0.0) for e in entries)
    return (["## Stage times", "", "Seconds each artifact took when it was made (cached ones are not rerun):", ""]
            + _table(["stage", "kind", "seconds", "host"], rows) + [f"In all: {total:.0f} s.", ""])
