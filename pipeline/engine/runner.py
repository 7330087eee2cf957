"""Runs the stale stages of a graph in dependency order, each into a temporary folder that is
promoted into the cache only when the stage returns.

A failing stage is recorded as failed and its dependants are skipped; independent branches
go on, and everything that succeeded stays cached.

Where a stage runs is its Executor's business (pipeline/engine/executors.py): `LocalExecutor`
(the default) runs each in this process as soon as it is reached; `RayExecutor`
(pipeline/engine/ray_executor.py) runs every stage whose inputs are ready as a Ray task, side by
side. Either way this process decides what is stale,
promotes the finished folders and keeps the cache's pointers.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field
from typing import Any

from pipeline.engine.cache import Store
from pipeline.engine.executors import Executor, LocalExecutor, Outcome, StageTask
from pipeline.engine.graph import Graph
from pipeline.engine.plan import Assessment, Planner
from pipeline.engine.progress import RunProgress
from pipeline.engine.viz import Recording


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
    crashed: list[str] = field(default_factory=list)
    """Those of `failed` that raised something other than a UserError (a bug, not bad input)."""
    skipped: list[str] = field(default_factory=list)


def stage_resources(stage, device: str) -> dict[str, float]:
    """What a stage asks of the machine it runs on: its kind's `resources(params, device)` if it
    has one, else one CPU."""
    declare = getattr(stage.module, "resources", None)
    return dict(declare(stage.params, device)) if declare else {"num_cpus": 1}


class Runner:
    def __init__(self, graph: Graph, store: Store, planner: Planner, progress: RunProgress,
                 recording: Recording, executor: Executor | None = None):
        self.graph = graph
        self.store = store
        self.planner = planner
        self.progress = progress
        self.recording = recording
        self.executor = executor or LocalExecutor()

    def run(self, selected: set[str], forced: set[str]) -> RunReport:
        report = RunReport()
        survey = self.planner.survey(forced)
        todo = [n for n in self.graph.stages if n in selected and survey[n].state != "fresh"]
        outputs: dict[str, str | None] = {}
        states: dict[str, str] = {}
        waiting: list[str] = []
        for name in self.graph.stages:
            if name not in selected:
                key = self.store.pointer(self.graph.name, name)
                outputs[name] = self.planner.output_of(key) if key and self.store.entry(key) else None
                if outputs[name] is None:
                    states[name] = "not selected and has never been built"
                elif survey[name].state != "fresh":
                    self.progress.say(f"note: {name} is not selected and is stale; using its last artifact")
            else:
                waiting.append(name)
        running: dict[str, tuple[Assessment, int, float, Any]] = {}
        index = 0
        while waiting or running:
            for name in list(waiting):  # in the graph's order: every stage whose inputs are settled
                stage = self.graph.stages[name]
                if any(u in running or u in waiting for u in stage.upstream):
                    continue
                waiting.remove(name)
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
                started = time.time()
                self.progress.stage_started(name, index, len(todo), "; ".join(a.reasons))
                handle = self.executor.start(self._task(a), stage_resources(stage, self.graph.device), self.store,
                                             self.recording, self.progress)
                if isinstance(handle, Outcome):
                    self._settle(a, index, len(todo), started, handle, outputs, states, report)
                else:
                    running[name] = (a, index, started, handle)
            if running:
                name, outcome = self.executor.wait({n: r[3] for n, r in running.items()})
                a, i, started, _ = running.pop(name)
                self._settle(a, i, len(todo), started, outcome, outputs, states, report)
        return report

    def _task(self, a: Assessment) -> StageTask:
        from pipeline.engine.context import InputArtifact

        stage = a.stage
        inputs = {}
        for slot in stage.inputs:
            inputs[slot.ref] = [InputArtifact(n, self.store.entry(self.store.pointer(self.graph.name, n)),
                                              self.graph.stages[n].labels, self.graph.stages[n].kind,
                                              self.graph.stages[n].module.__name__) for n in slot.instances]
        return StageTask(stage.name, stage.kind, stage.module.__name__, stage.params, self.graph.root,
                         self.graph.seed, self.graph.device, stage.labels, inputs)

    def _settle(self, a: Assessment, index: int, total: int, started: float, outcome: Outcome, outputs, states,
                report: RunReport) -> None:
        name = a.stage.name
        outputs[name] = self._finish(a, index, total, started, outcome)
        if outputs[name] is None:
            states[name] = "failed"
            report.failed.append(name)
            if not outcome.refused:
                report.crashed.append(name)
        else:
            report.ran.append(name)

    def _finish(self, a: Assessment, index: int, total: int, started: float, outcome: Outcome) -> str | None:
        """Promote a finished stage's folder, or record its failure; its output digest or None."""
        stage, key = a.stage, a.key
        assert key is not None and a.components is not None
        if outcome.note:
            self.progress.say(f"{stage.name}: {outcome.note}")
        if outcome.out is None:
            if outcome.trace:
                self.progress.say(f"stage {stage.name} failed:\n" + outcome.trace)
            elif outcome.refused:
                self.progress.say(f"error: stage {stage.name} failed: {outcome.error}")
            else:
                self.progress.say(f"stage {stage.name} failed: {outcome.error}")
            seconds = self.progress.stage_finished(stage.name, index, total, "FAILED")
            self.store.set_state(self.graph.name, stage.name, status="failed", key=key,
                                 error=(outcome.error or "failed").splitlines()[0][:300], seconds=seconds)
            if outcome.scratch is not None:
                self.store.discard(outcome.scratch)
            return None
        seconds = time.time() - started
        manifest = {"schema": a.components["schema"], "stage": stage.name, "kind": stage.kind,
                    "labels": stage.labels, "components": a.components, "started": started,
                    "seconds": seconds, "timings": outcome.timings, "host": socket.gethostname()}
        try:
            _, manifest = self.store.promote(outcome.out, key, manifest)
        except BaseException:  # e.g. Ctrl-C while hashing: nothing was promoted
            self.store.discard(outcome.out)
            raise
        finally:
            if outcome.scratch is not None:
                self.store.discard(outcome.scratch)
        self.store.set_pointer(self.graph.name, stage.name, key)
        self.store.set_state(self.graph.name, stage.name, status="ok", key=key, seconds=seconds)
        self.progress.stage_finished(stage.name, index, total, "done")
        return manifest["output"]
