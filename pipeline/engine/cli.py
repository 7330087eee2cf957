"""`pipeline run | status | dag | show | clean | kinds`.

User mistakes (a bad stages file, an unknown stage, a missing input file, and input data a
stage refuses) print one line and exit with status 2; a stage that crashed exits with 1; a lock
held past --lock-timeout with 3.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from pipeline.engine.errors import LockTimeout, UserError

DEFAULT_FILE = "stages.toml"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="pipeline", description="Run a Dex-NeRF stage graph with cached artifacts.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run every stale stage, in dependency order")
    run.add_argument("file", nargs="?", default=DEFAULT_FILE, help="stages file (default: stages.toml)")
    run.add_argument("--only", action="append", default=[], metavar="STAGE", help="run just this stage (repeatable)")
    run.add_argument("--from", dest="from_", action="append", default=[], metavar="STAGE",
                     help="run this stage and what follows it, not what it needs")
    run.add_argument("--until", action="append", default=[], metavar="STAGE",
                     help="run this stage and what it needs, nothing after")
    run.add_argument("--force", action="append", default=[], metavar="STAGE",
                     help="run this stage and what follows even if fresh (repeatable)")
    run.add_argument("--dry-run", action="store_true", help="print the plan and why; run nothing")
    run.add_argument("--rerun", default=None, metavar="MODE",
                     help="Rerun recording: save (default: OUTPUTS/<name>.rrd), save=FILE, spawn, "
                          "connect[=URL] or off")
    run.add_argument("--executor", choices=("local", "ray"), default="local",
                     help="local: each stage in this process, one after another (default); ray: every stage "
                          "whose inputs are ready as a Ray task (pip install -e \".[ray]\")")
    run.add_argument("--address", metavar="ADDRESS",
                     help="with --executor ray: the Ray cluster to join (default: start a local instance; "
                          "on a cluster the outputs folder must be a shared filesystem)")
    run.add_argument("--lock-timeout", type=float, default=600.0, metavar="SECONDS",
                     help="how long to wait for another run holding the outputs folder (default 600)")

    status = sub.add_parser("status", help="say for every stage whether it is fresh, and why not")
    status.add_argument("file", nargs="?", default=DEFAULT_FILE)

    dag = sub.add_parser("dag", help="draw the stage graph")
    dag.add_argument("file", nargs="?", default=DEFAULT_FILE)
    fmt = dag.add_mutually_exclusive_group()
    fmt.add_argument("--mermaid", action="store_true", help="Mermaid flowchart")
    fmt.add_argument("--dot", action="store_true", help="Graphviz dot")

    show = sub.add_parser("show", help="a stage's artifact folder, files and metrics")
    show.add_argument("stage")
    show.add_argument("file", nargs="?", default=DEFAULT_FILE)

    clean = sub.add_parser("clean", help="drop cache entries that no stage points to")
    clean.add_argument("file", nargs="?", default=DEFAULT_FILE)
    clean.add_argument("--dry-run", action="store_true", help="say what would go; delete nothing")
    clean.add_argument("--lock-timeout", type=float, default=600.0, metavar="SECONDS")

    kinds = sub.add_parser("kinds", help="list stage kinds and their parameters")
    kinds.add_argument("kind", nargs="?")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return {"run": cmd_run, "status": cmd_status, "dag": cmd_dag, "show": cmd_show,
                "clean": cmd_clean, "kinds": cmd_kinds}[args.command](args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except LockTimeout as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("interrupted: finished stages are cached; the interrupted one will run again", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `pipeline status | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _open(file: str):
    from pipeline.engine import graph as G
    from pipeline.engine.cache import Store
    from pipeline.engine.hashing import DigestCache
    from pipeline.engine.plan import Planner

    graph = G.load(file)
    store = Store(graph.outputs)
    digests = DigestCache(graph.outputs / ".digests.sqlite")
    return graph, store, digests, Planner(graph, store, digests)


def _rel(path: Path) -> str:
    try:
        return os.path.relpath(path)
    except ValueError:
        return str(path)


def cmd_run(args) -> int:
    from pipeline.engine.lock import OutputsLock
    from pipeline.engine.progress import RunProgress
    from pipeline.engine.runner import Runner, Selection
    from pipeline.engine.viz import Recording, RerunMode

    mode = RerunMode.parse(args.rerun)
    graph, store, digests, planner = _open(args.file)
    selected, forced = Selection(args.only, args.from_, args.until, args.force).apply(graph)
    if args.dry_run:
        survey = planner.survey(forced)
        _print_plan(graph, survey, selected)
        digests.close()
        return 0
    if args.address and args.executor != "ray":
        raise UserError("--address is for --executor ray")
    recording = Recording(mode, graph.name, graph.outputs / f"{graph.name}.rrd")
    store.create()
    lock = OutputsLock(graph.outputs)
    lock.acquire(args.lock_timeout)
    try:
        problem = store.check_owner(graph.name, graph.file)  # again, now that no other run can claim it
        if problem:
            raise UserError(problem)
        store.clear_tmp()
        started = time.monotonic()
        executor = None
        if args.executor == "ray":
            from pipeline.engine.ray_executor import RayExecutor

            executor = RayExecutor(args.address, recording)
        store.claim(graph.name, graph.file)
        with RunProgress() as progress:
            runner = Runner(graph, store, planner, progress, recording, executor)
            try:
                report = runner.run(selected, forced)
            finally:
                try:
                    runner.executor.close()
                finally:
                    recording.close()
                    digests.close()
        seconds = time.monotonic() - started
    finally:
        lock.release()
    parts = [f"{len(report.ran)} ran"]
    for label, names in (("fresh", report.fresh), ("cut off early (inputs unchanged)", report.cut_off),
                         ("failed", report.failed), ("skipped", report.skipped)):
        if names:
            parts.append(f"{len(names)} {label}")
    if not report.ran and not report.failed and not report.cut_off:
        print(f"nothing to do: {len(report.fresh)} stage(s) fresh ({seconds:.2f} s)", file=sys.stderr)
    else:
        failed = f"; failed: {', '.join(report.failed)} (see `pipeline status`)" if report.failed else ""
        print(f"{graph.name}: " + ", ".join(parts) + f" in {seconds:.1f} s" + failed, file=sys.stderr)
    if recording.file is not None:
        print(f"rerun recording: {_rel(recording.file)}  (open with: rerun {_rel(recording.file)})", file=sys.stderr)
    if report.failed:
        return 1 if report.crashed else 2
    return 1 if report.skipped else 0


STATE_LABEL = {"fresh": "fresh", "stale": "stale", "pending": "waiting"}


def _print_plan(graph, survey, selected) -> None:
    width = max((len(n) for n in graph.stages), default=0)
    would = [n for n in graph.stages if n in selected and survey[n].state != "fresh"]
    print(f"dry run of {graph.name}: {len(would)} of {len(graph.stages)} stage(s) would run")
    for name, a in survey.items():
        if name not in selected:
            print(f"  {'-':<8} {name:<{width}}  not selected")
        elif a.state == "fresh":
            print(f"  {'fresh':<8} {name:<{width}}" + ("  (restored from cache)" if a.restored else ""))
        elif a.state == "pending":
            print(f"  {'~':<8} {name:<{width}}  runs if its inputs' outputs change; " + "; ".join(a.reasons))
        else:
            print(f"  {'run':<8} {name:<{width}}  " + "; ".join(a.reasons))


def cmd_status(args) -> int:
    graph, store, digests, planner = _open(args.file)
    survey = planner.survey()
    digests.close()
    width = max((len(n) for n in graph.stages), default=0)
    print(f"pipeline {graph.name} ({graph.file}), outputs in {_rel(graph.outputs)}")
    counts: dict[str, int] = {}
    for name, a in survey.items():
        st = store.state(graph.name, name) or {}
        label = STATE_LABEL[a.state]
        if a.state != "fresh" and st.get("status") == "failed":
            label = "FAILED"
        counts[label] = counts.get(label, 0) + 1
        if a.state == "fresh":
            man = store.manifest(a.key) or {}
            when = time.strftime("%Y-%m-%d %H:%M", time.localtime(man.get("started", 0)))
            detail = f"{man.get('seconds', 0):.1f} s, built {when}"
            if a.restored:
                detail += " (an earlier result, restored from cache on the next run)"
        else:
            detail = "; ".join(a.reasons)
        print(f"  {label:<8} {name:<{width}}  {detail}")
    print("  " + ", ".join(f"{v} {k}" for k, v in counts.items()) if counts else "  no stages")
    return 0


def cmd_dag(args) -> int:
    from pipeline.engine import dagview, graph as G

    graph = G.load(args.file)
    print(dagview.mermaid(graph) if args.mermaid else dagview.dot(graph) if args.dot else dagview.text(graph))
    return 0


def cmd_show(args) -> int:
    graph, store, digests, planner = _open(args.file)
    names = graph.resolve(args.stage)
    survey = planner.survey()
    digests.close()
    for name in names:
        key = store.pointer(graph.name, name)
        folder = store.entry(key) if key else None
        print(f"{name}  (kind {graph.stages[name].kind}, {STATE_LABEL[survey[name].state]})")
        if folder is None:
            print("  never built")
            continue
        man = store.manifest(key) or {}
        print(f"  artifact: {_rel(store.pointer_path(graph.name, name))} -> {_rel(folder)}")
        print(f"  key:      {key}")
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(man.get("started", 0)))
        print(f"  built:    {when} on {man.get('host', '?')} in {man.get('seconds', 0):.2f} s")
        if man.get("timings"):
            print("  timings:  " + ", ".join(f"{k} {v:.2f} s" for k, v in man["timings"].items()))
        files = man.get("files", {})
        total = sum(f[0] for f in files.values())
        print(f"  files:    {len(files)}, {_size(total)}")
        groups: dict[str, list[int]] = {}
        for rel, (size, _m, _d) in sorted(files.items()):
            parent = rel.rpartition("/")[0]
            groups.setdefault(parent if len(files) > 20 and parent else rel, []).append(size)
        for name, sizes in groups.items():
            label = name if len(sizes) == 1 and name in files else f"{name}/ ({len(sizes)} files)"
            print(f"    {label:<40} {_size(sum(sizes)):>10}")
        for rel in sorted(files):
            if rel.endswith(".json") and Path(rel).name.startswith("metrics"):
                try:
                    metrics = json.loads((folder / rel).read_text())
                except (OSError, json.JSONDecodeError):
                    continue
                print(f"  {rel}:")
                for line in json.dumps(metrics, indent=2, sort_keys=True).splitlines():
                    print(f"    {line}")
    return 0


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def cmd_clean(args) -> int:
    from pipeline.engine import graph as G
    from pipeline.engine.cache import MARKER, Store
    from pipeline.engine.lock import OutputsLock

    graph = G.load(args.file)
    store = Store(graph.outputs)
    if not (graph.outputs / MARKER).is_file():  # absent, or empty: not yet the engine's
        print(f"nothing to clean: {_rel(graph.outputs)} holds no results")
        return 0
    with OutputsLock(graph.outputs) as lock:
        lock.acquire(args.lock_timeout)
        r = store.clean(graph.name, graph.file, set(graph.stages), dry_run=args.dry_run)
    verb = "would remove" if args.dry_run else "removed"
    print(f"{verb} {r['entries']} cache entr{'y' if r['entries'] == 1 else 'ies'}, {r['objects']} artifact "
          f"folder(s), {r['pointers']} pointer(s) of stages no longer in {graph.file}, {r['tmp']} temporary "
          f"folder(s): {_size(r['bytes'])}")
    return 0


def cmd_kinds(args) -> int:
    from pipeline.engine import graph as G

    names = [args.kind] if args.kind else G.known_kinds()
    if not names:
        print("no stage kinds in pipeline/stages/")
    for kind in names:
        module = G.load_kind(kind)
        doc = (module.__doc__ or "").strip().splitlines()
        print(f"{kind}: {doc[0] if doc else ''}")
        _print_params(module.Params, "  ")
    return 0


def _print_params(cls, indent: str, prefix: str = "") -> None:
    """Each field as `key = default  [type]` with its docstring; sub-tables field by field."""
    import dataclasses

    from pipeline.engine import params as P

    docs = P.field_docs(cls)
    hints = P.hints(cls)
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = dataclasses.MISSING
        if dataclasses.is_dataclass(default):
            print(f"{indent}[{prefix}{f.name}]" + (f"  {docs[f.name]}" if f.name in docs else ""))
            _print_params(type(default), indent + "  ", f"{prefix}{f.name}.")
            continue
        shown = "(required)" if default is dataclasses.MISSING else json.dumps(P.to_json(default))
        if len(shown) > 100:
            shown = shown[:97] + "..."
        print(f"{indent}{f.name} = {shown}  [{P.type_name(hints[f.name])}]")
        if f.name in docs:
            for line in docs[f.name].splitlines():
                print(f"{indent}    {line}")
