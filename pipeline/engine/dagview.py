"""Drawings of a stage graph: plain text, Mermaid and Graphviz dot."""

from __future__ import annotations

import re

from pipeline.engine.graph import Graph


def levels(graph: Graph) -> dict[str, int]:
    """Each instance's depth: 0 for stages with no inputs, else one more than its deepest input."""
    out: dict[str, int] = {}
    for name, stage in graph.stages.items():
        out[name] = 1 + max((out[u] for u in stage.upstream), default=-1)
    return out


def text(graph: Graph) -> str:
    lv = levels(graph)
    rows = [(f"{'  ' * lv[n]}{n}", s.kind, ", ".join(s.upstream)) for n, s in graph.stages.items()]
    width = max((len(r[0]) for r in rows), default=0)
    kind_w = max((len(r[1]) for r in rows), default=0)
    lines = [f"pipeline {graph.name} ({graph.file}): {len(rows)} stage(s)"]
    for name, kind, ups in rows:
        lines.append(f"{name:<{width}}  {kind:<{kind_w}}" + (f"  <- {ups}" if ups else ""))
    return "\n".join(lines)


def _node_id(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", name)


def mermaid(graph: Graph) -> str:
    lines = ["flowchart TD"]
    for name, stage in graph.stages.items():
        label = f"{name}<br/><i>{stage.kind}</i>".replace('"', "'")
        lines.append(f'    {_node_id(name)}["{label}"]')
    for name, stage in graph.stages.items():
        for up in stage.upstream:
            lines.append(f"    {_node_id(up)} --> {_node_id(name)}")
    return "\n".join(lines)


def dot(graph: Graph) -> str:
    lines = [f'digraph "{graph.name}" {{', "    rankdir=TB;", "    node [shape=box];"]
    for name, stage in graph.stages.items():
        lines.append(f'    "{name}" [label="{name}\\n({stage.kind})"];')
    for name, stage in graph.stages.items():
        for up in stage.upstream:
            lines.append(f'    "{up}" -> "{name}";')
    lines.append("}")
    return "\n".join(lines)
