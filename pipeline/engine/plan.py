"""Cache keys and freshness: which stages must run, and why.

A stage's key hashes its name, its kind's code (normalized, with its first-party imports), its
parameters, the pipeline seed, the content digest of each input stage's *output* (so a rerun
that reproduces the same bytes leaves what follows fresh: early cutoff), the digests of the
files it reads, the versions of the numeric and robotics libraries, and the cache schema.
The parts are kept in each entry's manifest, so that `status` can say what changed.
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

from pipeline.engine import params as P
from pipeline.engine.cache import SCHEMA_VERSION, Store
from pipeline.engine.codehash import code_digests
from pipeline.engine.graph import Graph, Stage
from pipeline.engine.hashing import DigestCache, json_digest

LIBRARIES = ("numpy", "taichi", "warp-lang", "pybullet", "rerun-sdk")


@lru_cache(maxsize=1)
def library_versions() -> dict[str, str]:
    out = {}
    for lib in LIBRARIES:
        try:
            out[lib] = importlib.metadata.version(lib)
        except importlib.metadata.PackageNotFoundError:
            out[lib] = "absent"
    return out


@dataclass
class Assessment:
    stage: Stage
    state: str
    """'fresh', 'stale' (will run) or 'pending' (an input is not known yet)."""
    key: str | None = None
    components: dict[str, Any] | None = None
    reasons: list[str] = field(default_factory=list)
    restored: bool = False
    """Fresh through an older cache entry that the stage did not point to (e.g. a reverted edit)."""


class Planner:
    def __init__(self, graph: Graph, store: Store, digests: DigestCache):
        self.graph = graph
        self.store = store
        self.digests = digests
        self._code: dict[str, dict[str, str]] = {}

    def code(self, stage: Stage) -> dict[str, str]:
        modname = stage.module.__name__
        if modname not in self._code:
            self._code[modname] = code_digests(modname, self.digests)
        return self._code[modname]

    def components(self, stage: Stage, outputs: dict[str, str]) -> dict[str, Any]:
        return {
            "schema": SCHEMA_VERSION,
            "stage": stage.name,  # ctx.name and ctx.rng() depend on it
            "kind": stage.kind,
            "code": self.code(stage),
            "params": stage.params_json,
            "seed": self.graph.seed,
            "inputs": {slot.ref: {n: outputs[n] for n in slot.instances} for slot in stage.inputs},
            "files": {k: self.digests.path(p) for k, p in P.input_paths(stage.params).items()},
            "versions": library_versions(),
        }

    def assess(self, stage: Stage, outputs: dict[str, str | None], forced: bool = False,
               upstream_states: dict[str, str] | None = None) -> Assessment:
        """Judge one stage, given the output digests of its inputs (None: not known yet)."""
        unknown = [n for n in stage.upstream if outputs.get(n) is None]
        if unknown:
            by_state: dict[str, list[str]] = {}
            for n in unknown:
                by_state.setdefault((upstream_states or {}).get(n, "not built"), []).append(n)
            reasons = [f"after {', '.join(ns)} ({st})" for st, ns in by_state.items()]
            return Assessment(stage, "pending", reasons=reasons)
        comps = self.components(stage, outputs)  # type: ignore[arg-type]
        key = json_digest(comps)
        pointer = self.store.pointer(self.graph.name, stage.name)
        if forced:
            return Assessment(stage, "stale", key, comps, ["forced"])
        if self.store.entry(key) is not None:
            problems = self.store.problems(key, self.digests.file)
            if not problems:
                return Assessment(stage, "fresh", key, comps, restored=pointer != key)
            return Assessment(stage, "stale", key, comps, problems)
        reasons = []
        state = self.store.state(self.graph.name, stage.name)
        if state and state.get("status") == "failed" and state.get("key") == key:
            reasons.append(f"last run failed: {state.get('error', '?')}")
        old = self.store.manifest(pointer) if pointer else None
        if old is None:
            reasons.append("never run" if pointer is None else "its last artifact is gone")
        else:
            reasons.extend(explain(old.get("components", {}), comps))
        return Assessment(stage, "stale", key, comps, reasons or ["cache key changed"])

    def survey(self, forced: set[str] = frozenset()) -> dict[str, Assessment]:
        """Every stage's state as things are now, without running anything (for status, dry run)."""
        out: dict[str, Assessment] = {}
        outputs: dict[str, str | None] = {}
        states: dict[str, str] = {}
        for name, stage in self.graph.stages.items():
            a = self.assess(stage, outputs, forced=name in forced, upstream_states=states)
            out[name] = a
            states[name] = {"stale": "will run", "pending": "may run"}.get(a.state, a.state)
            outputs[name] = self.output_of(a.key) if a.state == "fresh" else None
        return out

    def output_of(self, key: str | None) -> str | None:
        man = self.store.manifest(key) if key else None
        return man.get("output") if man else None


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out or {prefix.rstrip("."): {}}
    return {prefix.rstrip("."): value}


def explain(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Human reasons for the difference between two keys' components."""
    reasons = []
    if old.get("schema") != new["schema"]:
        reasons.append(f"cache schema {old.get('schema')} -> {new['schema']}")
    if old.get("kind") != new["kind"]:
        reasons.append(f"kind {old.get('kind')!r} -> {new['kind']!r}")
    old_code, new_code = old.get("code", {}), new["code"]
    for f in sorted(set(old_code) | set(new_code)):
        if f not in old_code:
            reasons.append(f"code file {f} is new to this stage")
        elif f not in new_code:
            reasons.append(f"code file {f} is no longer imported")
        elif old_code[f] != new_code[f]:
            reasons.append(f"code changed: {f}")
    old_p, new_p = _flatten(old.get("params", {})), _flatten(new["params"])
    for k in sorted(set(old_p) | set(new_p)):
        if old_p.get(k, "<unset>") != new_p.get(k, "<unset>"):
            reasons.append(f"parameter {k}: {old_p.get(k, '<unset>')!r} -> {new_p.get(k, '<unset>')!r}")
    if old.get("seed") != new["seed"]:
        reasons.append(f"pipeline seed {old.get('seed')} -> {new['seed']}")
    old_in, new_in = old.get("inputs", {}), new["inputs"]
    for ref in sorted(set(old_in) | set(new_in)):
        if ref not in old_in:
            reasons.append(f"new input {ref}")
        elif ref not in new_in:
            reasons.append(f"input {ref} removed")
        elif old_in[ref] != new_in[ref]:
            a, b = old_in[ref], new_in[ref]
            changed = [n for n in b if n in a and a[n] != b[n]]
            if set(a) != set(b):
                reasons.append(f"input {ref} now means {', '.join(b) or 'nothing'}")
            for n in changed:
                reasons.append(f"upstream {n} produced new output")
    old_f, new_f = old.get("files", {}), new["files"]
    for k in sorted(set(old_f) | set(new_f)):
        if old_f.get(k) != new_f.get(k):
            reasons.append(f"input file of parameter {k} changed")
    old_v, new_v = old.get("versions", {}), new["versions"]
    for lib in sorted(set(old_v) | set(new_v)):
        if old_v.get(lib) != new_v.get(lib):
            reasons.append(f"{lib} {old_v.get(lib)} -> {new_v.get(lib)}")
    return reasons
