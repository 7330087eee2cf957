"""The clutter-removal report: grasp success rate (GSR) and declutter rate (DR) per depth method
and layout, as VGN and GIGA report them, with the published anchors beside them, the time per
step by phase, the warm-started NeRF against one trained from scratch on the same piles, and
every round.

Inputs: declutter stages (one round each) and, optionally, the train stages of their piles' first
NeRFs, whose training time (their manifests') then counts in the first step of each round that
starts from them. Writes report.md and metrics.json (the same numbers).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import json

from pipeline.engine.artifacts import Artifact, Outputs, read_json
from pipeline.engine.cache import MANIFEST
from pipeline.engine.errors import UserError
from pipeline.engine.params import ParamError

ANCHORS = [
    # (system, objects, layout, GSR %, DR %, where)
    ("VGN", "opaque", "packed", 74.5, 79.2, "Breyer et al., CoRL 2020, as GIGA reports it"),
    ("GIGA", "opaque", "packed", 83.5, 84.3, "Jiang et al., RSS 2021"),
    ("VGN", "opaque", "pile", 60.7, 44.0, "as GIGA reports it"),
    ("GIGA", "opaque", "pile", 69.3, 49.8, "Jiang et al., RSS 2021"),
    ("Evo-NeRF, weights re-used", "transparent", "6 physical scenes", None, 72.0, "Kerr et al., CoRL 2022"),
    ("Evo-NeRF, from scratch", "transparent", "6 physical scenes", None, 76.0, "Kerr et al., CoRL 2022"),
]
"""Published clutter-removal results: GIGA's Table I (5 objects a round, simulated), Evo-NeRF's
physical rounds (61 % less sensing time re-using weights; 89 % over 27 single-object trials)."""

PHASES = ("capture", "training", "depth", "planning", "execution")


@dataclass
class Params:
    title: str = "Clutter removal"
    """The report's heading."""


OUTPUTS = Outputs(
    report=Artifact("report.md", "GSR and DR per method and layout, the anchors, time per step, every round"),
    metrics=Artifact("metrics.json", "the same numbers", read=read_json),
)


def check_inputs(p: Params, upstream) -> None:
    from pipeline.engine.artifacts import declaring, listed

    if not declaring(upstream, "round"):
        raise ParamError("inputs", f"expected declutter stages among the inputs; got {listed(upstream)}")


def run(ctx, p: Params) -> None:
    rounds, first_nerfs = [], []
    inputs = ctx.upstream()
    for inp in inputs:
        if inp.declares("model"):
            try:
                seconds = json.loads((inp.folder / MANIFEST).read_text())["timings"]["training"]
            except (OSError, ValueError, KeyError, TypeError):
                raise UserError(f"declutter_report: train stage {inp.name} has no training time in its "
                                f"manifest") from None
            first_nerfs.append((inp.labels, float(seconds)))
        elif not inp.declares("round"):
            raise UserError(f"declutter_report: input {inp.name} (kind {inp.kind}) is neither a declutter round nor "
                            "a train stage")
    for inp in inputs:
        if not inp.declares("round"):
            continue
        r = inp.read("round")
        r["stage"] = inp.name
        r["seconds"] = [dict(st) for st in inp.read("times")["steps"]]
        if r["schedule"]["first_nerf_steps"] and r["seconds"]:
            # The first NeRF of this round's pile: the train input whose matrix values agree.
            same = [t for labels, t in first_nerfs if all(inp.labels.get(k) == v for k, v in labels.items())]
            if len(same) == 1:
                r["seconds"][0]["training"] = r["seconds"][0].get("training", 0.0) + same[0]
        rounds.append(r)
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rounds:
        groups[(_label(r), r.get("layout", ""))].append(r)
    table = {f"{m} / {layout}": _totals(rs) for (m, layout), rs in sorted(groups.items())}
    lines = [f"# {p.title}", "", _protocol(rounds), "", "## Grasp success and declutter rate", "",
             "| method | layout | rounds | objects | grasps | lifted | GSR % | DR % | objects lost |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (m, layout), rs in sorted(groups.items()):
        t = table[f"{m} / {layout}"]
        lines.append(f"| {m} | {layout} | {t['rounds']} | {t['objects']} | {t['grasps']} | {t['lifted']} | "
                     f"{_pct(t['grasp_success_rate'])} | {_pct(t['declutter_rate'])} | {t['lost']} |")
    lines += ["", "Published, for comparison (5 objects a round in simulation; Evo-NeRF on a physical robot):", "",
              "| system | objects | layout | GSR % | DR % | source |", "|---|---|---|---|---|---|"]
    lines += [f"| {s} | {o} | {lay} | {'-' if g is None else g} | {d} | {src} |" for s, o, lay, g, d, src in ANCHORS]
    lines += ["", "## Time per step", "",
              "Capture is the real rig's time (views x the stated seconds per view); training, depth and "
              "planning are this machine's wall time (the first step's training is the pile's first NeRF's, where "
              "its train stage is an input of the report); execution is the trial's simulated time, the robot's.",
              "",
              "| method | layout | steps | " + " | ".join(f"{ph} s" for ph in PHASES) + " | s per round |",
              "|---|---|---|" + "---|" * (len(PHASES) + 1)]
    for (m, layout), rs in sorted(groups.items()):
        t = table[f"{m} / {layout}"]
        lines.append(f"| {m} | {layout} | {t['steps']} | " + " | ".join(f"{t['seconds_per_step'][ph]:.1f}"
                                                                          for ph in PHASES)
                     + f" | {t['seconds_per_round']:.0f} |")
    comparison = _warm_against_scratch(rounds)
    if comparison:
        lines += ["", "## Warm start against training from scratch, on the same piles", "",
                  "| method | piles | DR % warm | DR % scratch | training s warm | training s scratch | ratio |",
                  "|---|---|---|---|---|---|---|"]
        for c in comparison:
            lines.append(f"| {c['method']} | {c['piles']} | {_pct(c['declutter_rate_warm'])} | "
                         f"{_pct(c['declutter_rate_scratch'])} | {c['training_seconds_warm']:.0f} | "
                         f"{c['training_seconds_scratch']:.0f} | {c['training_ratio']:.2f} |")
    per_object = _per_object(groups)
    objects = sorted({o for counts in per_object.values() for o in counts})
    lines += ["", "## Cleared per object", "", "Rounds in which each object was cleared, of the rounds it was in.", "",
              "| method | layout | " + " | ".join(objects) + " |", "|---|---|" + "---|" * len(objects)]
    for key, counts in per_object.items():
        m, layout = key
        lines.append(f"| {m} | {layout} | " + " | ".join(
            f"{counts[o][0]}/{counts[o][1]}" if o in counts else "-" for o in objects) + " |")
    lines += ["", "## Rounds", "", "| method | pile | objects | grasps | lifted | cleared | lost | ended |",
              "|---|---|---|---|---|---|---|---|"]
    for r in sorted(rounds, key=lambda r: (_label(r), r["pile"])):
        lines.append(f"| {_label(r)} | {r['pile']} | {r['objects']} | {r['grasps']} | {r['lifted']} | "
                     f"{r['cleared']} | {r['lost']} | {r['end_reason']} |")
    text = "\n".join(lines) + "\n"
    OUTPUTS.path(ctx.out, "report").write_text(text)
    ctx.log.document("report", text)
    ctx.write_metrics({"methods": table, "warm_against_scratch": comparison,
                       "cleared_per_object": {f"{m} / {layout}": counts for (m, layout), counts in per_object.items()}})


def _label(r: dict) -> str:
    scratch = r["method"] in ("threshold", "vanilla") and not r["warm_start"]
    return r["method"] + (" (from scratch)" if scratch else "")


def _totals(rounds: list[dict]) -> dict:
    """GSR and DR over rounds as VGN sums them (every grasp, every object), and mean seconds."""
    objects = sum(r["objects"] for r in rounds)
    grasps = sum(r["grasps"] for r in rounds)
    lifted = sum(r["lifted"] for r in rounds)
    steps = [s for r in rounds for s in r["seconds"]]
    per_step = {ph: sum(s.get(ph, 0.0) for s in steps) / max(len(steps), 1) for ph in PHASES}
    per_round = sum(s.get(ph, 0.0) for s in steps for ph in PHASES) / max(len(rounds), 1)
    return {"rounds": len(rounds), "objects": objects, "grasps": grasps, "lifted": lifted,
            "cleared": sum(r["cleared"] for r in rounds), "lost": sum(r["lost"] for r in rounds), "steps": len(steps),
            "grasp_success_rate": lifted / grasps if grasps else None,
            "declutter_rate": sum(r["cleared"] for r in rounds) / objects if objects else None,
            "seconds_per_step": per_step, "seconds_per_round": per_round,
            "training_seconds": sum(s.get("training", 0.0) for s in steps)}


def _per_object(groups: dict) -> dict:
    """{(method, layout): {object: (rounds it was cleared in, rounds it was in)}}, objects named
    without the scene's index prefix (00_wineglass: wineglass)."""
    out = {}
    for key, rounds in sorted(groups.items()):
        counts: dict[str, list[int]] = {}
        for r in rounds:
            cleared = {st["removed"] for st in r["steps"] if st["removed"]}
            for name in r["object_names"]:
                c = counts.setdefault(name.split("_", 1)[-1] if name[:2].isdigit() else name, [0, 0])
                c[0] += name in cleared
                c[1] += 1
        out[key] = {k: tuple(v) for k, v in counts.items()}
    return out


def _warm_against_scratch(rounds: list[dict]) -> list[dict]:
    """For each NeRF method with rounds both warm-started and from scratch, on the piles both
    ran: their DR and their training time."""
    out = []
    for method in ("threshold", "vanilla"):
        warm = {r["pile"]: r for r in rounds if r["method"] == method and r["warm_start"]}
        scratch = {r["pile"]: r for r in rounds if r["method"] == method and not r["warm_start"]}
        piles = sorted(warm.keys() & scratch.keys())
        if not piles:
            continue
        w, s = _totals([warm[k] for k in piles]), _totals([scratch[k] for k in piles])
        out.append({"method": method, "piles": len(piles), "declutter_rate_warm": w["declutter_rate"],
                    "declutter_rate_scratch": s["declutter_rate"], "training_seconds_warm": w["training_seconds"],
                    "training_seconds_scratch": s["training_seconds"],
                    "training_ratio": w["training_seconds"] / s["training_seconds"] if s["training_seconds"] else 0.0})
    return out


def _protocol(rounds: list[dict]) -> str:
    schedules = {(r["schedule"]["first_nerf_steps"], r["schedule"]["update_steps"], r["schedule"]["views_per_update"])
                 for r in rounds if r["schedule"]["first_nerf_steps"]}
    text = ("Each round clears one pile: a step plans on the method's depth of the pile as it is and the YuMi "
            "executes the best collision-free grasp; a lifted object is taken away, the others stay where physics "
            "left them. A round ends when the table is clear, after `max_failures` (2 unless set) failed grasps in a "
            "row or when no grasp is found. GSR: lifted / grasps tried; DR: objects cleared / objects in the "
            "piles.")
    for first, update, views in sorted(schedules, key=str):
        text += (f" NeRF schedule: the first field trained {first} steps on the untouched pile; after each grasp "
                 f"{views} views captured and " + (f"{update} steps from the previous field."
                                                   if update != "from scratch" else f"a new field of {first} steps."))
    return text


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"
