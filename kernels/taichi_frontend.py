"""Taichi's frontend, made to look up each kernel's source and build each position message once.

Every time Taichi 1.7 turns a kernel or ti.func into IR (each new instance of a kernel, each
call of a ti.func inside one, and on a warm start every kernel again, to find it in the offline
cache), it
- reads the function's source through `inspect` (`getsourcefile`, `getsourcelines`: a search
  of sys.modules and a tokenizer pass each time), and
- formats a message for every AST node it visits: the file, the line and that line again with
  carets under the node, wrapped to 80 columns by textwrap (`ASTTransformerContext.get_pos_info`),
  kept for error messages and debug info. A body unrolled by ti.static is visited once per
  iteration, so a training step's kernels ask for 19 000 messages of which 4 000 differ.
On the dev VM the two cost a warm start about 0.6 and 0.7 s of its 4.4 s first step
(benchmarks/history/gpu_speed.md, "More threads for the march and the render, fewer host draws,
a faster frontend").

`install()` keeps each function's source by its code object, and each message by what decides
it (the function's file, first line, name and indent; the node's kind and its start and end
positions), so Taichi gets what it would have computed. It patches internals checked against
Taichi 1.7.4 only; with another Taichi, one that lacks them, or DEXNERF_FAST_COMPILE=0 in the
environment, nothing is patched.
"""

from __future__ import annotations

import os

import taichi as ti

CHECKED_VERSIONS = {(1, 7, 4)}

_messages: dict[tuple, str] = {}
_sources: dict[tuple, object] = {}


def _internals():
    """(Taichi's kernel module, its AST context class), or None where they are not as checked."""
    try:
        from taichi.lang import kernel_impl
        from taichi.lang.ast import ast_transformer_utils as utils
    except ImportError:
        return None
    context = getattr(utils, "ASTTransformerContext", None)
    needed = (getattr(context, "get_pos_info", None), getattr(kernel_impl, "getsourcefile", None),
              getattr(kernel_impl, "getsourcelines", None))
    return None if None in needed else (kernel_impl, context)


def install() -> bool:
    """Patch Taichi's frontend where allowed; whether it is patched now."""
    found = _internals()
    if found is None:
        return False
    kernel_impl, context = found
    if getattr(context.get_pos_info, "_memoized", False):
        return True
    if os.environ.get("DEXNERF_FAST_COMPILE") == "0" or tuple(ti.__version__) not in CHECKED_VERSIONS:
        return False
    position, source_file, source_lines = context.get_pos_info, kernel_impl.getsourcefile, kernel_impl.getsourcelines

    def get_pos_info(self, node):
        key = (self.file, self.lineno_offset, self.func.func.__name__, self.indent, type(node), node.lineno,
               node.col_offset, getattr(node, "end_lineno", None), getattr(node, "end_col_offset", None))
        message = _messages.get(key)
        if message is None:
            message = _messages[key] = position(self, node)
        return message

    def by_code(lookup, kind):
        def cached(obj):
            key = (kind, getattr(obj, "__code__", obj))
            if key not in _sources:
                _sources[key] = lookup(obj)
            return _sources[key]
        return cached

    originals = (position, source_file, source_lines)
    get_pos_info._memoized = True
    get_pos_info._originals = originals
    context.get_pos_info = get_pos_info
    kernel_impl.getsourcefile = by_code(source_file, "file")
    kernel_impl.getsourcelines = by_code(source_lines, "lines")
    return True


def uninstall() -> None:
    """Taichi's own functions again (for tests)."""
    found = _internals()
    if found is None:
        return
    kernel_impl, context = found
    current = context.get_pos_info
    if getattr(current, "_memoized", False):
        context.get_pos_info, kernel_impl.getsourcefile, kernel_impl.getsourcelines = current._originals
    _messages.clear()
    _sources.clear()
