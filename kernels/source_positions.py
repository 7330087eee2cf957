"""Taichi's frontend, made to build each source-position message once.

While Taichi 1.7 turns a kernel's Python AST into its IR, it formats a message for every AST
node it visits: the file, the line and that line again with carets under the node, wrapped to
80 columns by textwrap (`ASTTransformerContext.get_pos_info`), kept for error messages and
debug info. A body unrolled by ti.static is visited once per iteration, and so is every
ti.func at each call, so a training step's kernels ask for 19 000 messages of which 4 000
differ. That cost a warm start (every kernel's IR rebuilt to look it up in the offline cache)
0.7 of its 4.4 s first step on the dev VM (benchmarks/RESULTS.md, "GPU speed (issue 10,
session 13)").

`install()` keeps each message by what decides it (the function's file, first line, name and
indent; the node's kind and its start and end positions), so every message is the one Taichi
would have built. It patches an internal checked against Taichi 1.7.4 only; with another
Taichi, one that lacks it, or DEXNERF_FAST_COMPILE=0 in the environment, nothing is patched.
"""

from __future__ import annotations

import os

import taichi as ti

CHECKED_VERSIONS = {(1, 7, 4)}

_messages: dict[tuple, str] = {}


def install() -> bool:
    """Patch Taichi's frontend where allowed; whether it is patched now."""
    try:
        from taichi.lang.ast import ast_transformer_utils as utils
    except ImportError:
        return False
    context = getattr(utils, "ASTTransformerContext", None)
    original = getattr(context, "get_pos_info", None)
    if original is None:
        return False
    if getattr(original, "_memoized", False):
        return True
    if os.environ.get("DEXNERF_FAST_COMPILE") == "0" or tuple(ti.__version__) not in CHECKED_VERSIONS:
        return False

    def get_pos_info(self, node):
        key = (self.file, self.lineno_offset, self.func.func.__name__, self.indent, type(node), node.lineno,
               node.col_offset, getattr(node, "end_lineno", None), getattr(node, "end_col_offset", None))
        message = _messages.get(key)
        if message is None:
            message = _messages[key] = original(self, node)
        return message

    get_pos_info._memoized = True
    get_pos_info._original = original
    context.get_pos_info = get_pos_info
    return True


def uninstall() -> None:
    """Taichi's own get_pos_info again (for tests)."""
    from taichi.lang.ast import ast_transformer_utils as utils

    current = utils.ASTTransformerContext.get_pos_info
    if getattr(current, "_memoized", False):
        utils.ASTTransformerContext.get_pos_info = current._original
    _messages.clear()
