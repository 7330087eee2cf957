"""Runs the stale stages of a graph in dependency order, each into a temporary folder that is
promoted into the cache only when the stage returns.

A failing stage is recorded as failed and its dependants are skipped; independent branches
go on, and everything that succeeded stays cached.
"""

from __future__ import annotations

import socket
import time
import traceback
from dataclasses import dataclass, field

from pipeline.cache import MANIFEST, Store
from pipeline.errors import UserError
from pipeline.graph import Graph
from pipeline.plan import Assessment, Planner
from pipeline.progress import RunProgress
from pipeline.viz import Recording


@dataclass
class Selection:
    only: list[str] = field(default_factory=list)
    from_: list[str] = field(default_factory=list)
    until: list[str] = field(default_factory=list)
    force: list[str] = field(default_factory=list)

    def apply(self, graph: Graph) -> tuple[set[str], set[str]]:
        """(the stages this run may run, the stages it must run whatever their state)."""
        def names(refs: list[str], flag: str) -> set[str]:
            out: set[str] = set()
            for ref in refs:
                out.update(graph.resolve(ref, what=f"stage in {flag}"))
            return out

        selected = set(graph.stages)
        if self.only:
            selected = names(self.only, "--only")
        if self.from_:
            selected &= graph.downstream(names(self.from_, "--from"))
        if self.until:
            selected &= graph.upstream_closure(names(self.until, "--until"))
        forced = graph.downstream(names(self.force, "--force")) & selected if self.force else set()
        return selected, forced


@dataclass
class RunReport:
    ran: list[str] = field(default_factory=list)
    fresh: list[str] = field(default_factory=list)
    cut_off: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


class Runner:
    def __init__(self, graph: Graph, store: Store, planner: Planner, progress: RunProgress,
                 recording: Recording):
        self.graph = graph
        self.store = store
        self.planner = planner
        self.progress = progress
        self.recording = recording

    def run(self, selected: set[str], forced: set[str]) -> RunReport:
        report = RunReport()
        survey = self.planner.survey(forced)
        todo = [n for n in self.graph.stages if n in selected and survey[n].state != "fresh"]
        outputs: dict[str, str | None] = {}
        states: dict[str, str] = {}
        index = 0
        for name, stage in self.graph.stages.items():
            if name not in selected:
                key = self.store.pointer(self.graph.name, name)
                outputs[name] = self.planner.output_of(key) if key and self.store.entry(key) else None
                if outputs[name] is None:
                    states[name] = "not selected and has never been built"
                elif survey[name].state != "fresh":
                    self.progress.say(f"note: {name} is not selected and is stale; using its last artifact")
                continue
            a = self.planner.assess(stage, outputs, forced=name in forced, upstream_states=states)
            if a.state == "pending":
                outputs[name], states[name] = None, "skipped"
                report.skipped.append(name)
                self.progress.say(f"skip {name}: " + "; ".join(a.reasons))
                continue
            if a.state == "fresh":
                if a.restored:
                    self.store.set_pointer(self.graph.name, name, a.key)  # type: ignore[arg-type]
                outputs[name] = self.planner.output_of(a.key)
                if name in todo:
                    index += 1
                    report.cut_off.append(name)
                    self.progress.say(f"[{index}/{len(todo)}] {name} fresh: its inputs' outputs did not change")
                else:
                    report.fresh.append(name)
                continue
            index += 1
            outputs[name] = self._execute(a, index, len(todo))
            if outputs[name] is None:
                states[name] = "failed"
                report.failed.append(name)
            else:
                report.ran.append(name)
        return report

    def _execute(self, a: Assessment, index: int, total: int) -> str | None:
        """Run one stage; return its output digest, or None if it failed."""
        from pipeline.context import InputArtifact, StageContext

        stage, key = a.stage, a.key
        assert key is not None and a.components is not None
        inputs = {}
        for slot in stage.inputs:
            inputs[slot.ref] = [InputArtifact(n, self.store.entry(self.store.pointer(self.graph.name, n)),
                                              self.graph.stages[n].labels) for n in slot.instances]
        log = self.recording.stage(stage.name)
        tmp = self.store.new_tmp(stage.name)
        self.progress.stage_started(stage.name, index, total, "; ".join(a.reasons))
        ctx = StageContext(name=stage.name, kind=stage.kind, out=tmp, root=self.graph.root,
                           seed=self.graph.seed, device=self.graph.device, log=log, labels=stage.labels,
                           _inputs=inputs, _progress=self.progress)
        started = time.time()
        try:
            stage.module.run(ctx, stage.params)
            if (tmp / MANIFEST).exists():
                raise UserError(f"a stage may not write {MANIFEST} into its artifact folder; the engine owns that name")
        except KeyboardInterrupt:
            self.store.discard(tmp)
            raise
        except BaseException as e:  # noqa: BLE001 - a stage's failure is reported, not fatal
            self.store.discard(tmp)
            if isinstance(e, UserError):  # the stage found a problem with what it was given
                error = str(e)
                self.progress.say(f"stage {stage.name} failed: {error}")
            else:
                error = f"{type(e).__name__}: {e}".strip()
                self.progress.say(f"stage {stage.name} failed:\n" + traceback.format_exc().rstrip())
            seconds = self.progress.stage_finished(stage.name, index, total, "FAILED")
            self.store.set_state(self.graph.name, stage.name, status="failed", key=key,
                                 error=error.splitlines()[0][:300], seconds=seconds)
            return None
        seconds = time.time() - started
        manifest = {"schema": a.components["schema"], "stage": stage.name, "kind": stage.kind,
                    "labels": stage.labels, "components": a.components, "started": started,
                    "seconds": seconds, "timings": ctx.timings, "host": socket.gethostname()}
        try:
            _, manifest = self.store.promote(tmp, key, manifest)
        except BaseException:  # e.g. Ctrl-C while hashing: nothing was promoted
            self.store.discard(tmp)
            raise
        self.store.set_pointer(self.graph.name, stage.name, key)
        self.store.set_state(self.graph.name, stage.name, status="ok", key=key, seconds=seconds)
        self.progress.stage_finished(stage.name, index, total, "done")
        return manifest["output"]
