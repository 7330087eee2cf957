"""Fully connected layers without bias: forward, input gradient and weight gradient.

Shapes: x (n, k), W (j, k), y (n, j). Every pass is one product y = x M: the forward's M is W^T,
the input gradient's (dx = dy W) is W. M is read in one of two layouts, each pass getting it
either as W itself or as a transposed copy (mlp.transpose_all) of it:
- input-major, M stored (k, j), for GPUs: the tasks next to each other, each on its own outputs,
  read neighbouring weights, so a warp's weight loads fall in one or two cache lines;
- output-major, M^T stored (j, k), for CPUs: a task's weights for one output lie contiguous
  along k, as its inputs do (3x faster on 2 x64 cores than input-major).
The ReLU's backward is fused into the input gradient. The weight gradient sums over samples in
`chunks` slices in parallel and adds each slice's partial sum once (per-sample atomics on every
weight are the classic trap of a handwritten MLP backward).
"""

import taichi as ti

from kernels.launch import in_fives, kernel
from kernels.nerf.device import on_cpu


TILE_ROWS = {False: 4, True: 4}
"""Samples per register tile of the blocked layers, by layout (CPU: output-major; GPU: input-major)."""


SUM_PARTS = 32
"""Parts the GPU's weight gradient sums its slices' partials in: each weight's 1024 partials
summed by one thread are 1024 loads one after another on a few thousand threads, too few to hide
their latency; 32 threads a weight each sum 32, then one sums the 32."""


def input_major() -> bool:
    """The layout for the device Taichi runs on: input-major unless it is a CPU."""
    return not on_cpu()


def linear_forward(x, m, y, n: int, relu: int, major: bool = False) -> None:
    """y = x W^T (then ReLU when `relu`), given m = W^T stored input-major (k, j) when `major`,
    else W (j, k) itself.

    Layers with a multiple of 4 outputs run register-blocked: each task computes a 4 x 4 tile
    (4 samples x 4 outputs) with 16 accumulators, reading each input once per 4 outputs and each
    weight once per 4 samples, 2-4x faster than one output per task on 2 x64 cores. Others
    (the 3 colour outputs) run one output per task: narrow inputs (up to 16) with the input row
    in registers, wider ones with a plain loop."""
    _linear(x, m, y, n, relu, y, False, major)


def linear_backward_input(grad_y, m, grad_x, n: int, gate=None, major: bool = False) -> None:
    """grad_x = grad_y W, given m = W (j, k) itself when `major` (it is this product's
    input-major matrix), else W^T (k, j). With `gate`, the ReLU output this layer read, the
    gradient is zeroed where that output was clamped (the ReLU's backward, fused)."""
    _linear(grad_y, m, grad_x, n, 0, grad_x if gate is None else gate, gate is not None, major)


def _linear(x, m, y, n, relu, gate, gated, major) -> None:
    ins, outs = m.shape if major else m.shape[::-1]
    if outs % 4 == 0:
        _linear_blocked(x, m, y, n, relu, gate, gated, major, TILE_ROWS[major])
    elif ins <= 16:
        _linear_narrow(x, m, y, n, relu, gate, gated, ins, major)
    else:
        _linear_wide(x, m, y, n, relu, gate, gated, major)


@ti.func
def _weight(m: ti.template(), k, j, major: ti.template()):
    """M[k, j] in either layout."""
    v = 0.0
    if ti.static(major):
        v = m[k, j]
    else:
        v = m[j, k]
    return v


@ti.func
def _shape(m: ti.template(), major: ti.template()):
    """(inputs, outputs) of the product."""
    ins, outs = m.shape[1], m.shape[0]
    if ti.static(major):
        ins, outs = m.shape[0], m.shape[1]
    return ins, outs


@ti.func
def _activate(s, i, j, relu: ti.i32, gate: ti.template(), gated: ti.template()):
    """The ReLU (forward) or the ReLU gate of the layer's input (input gradient) on output (i, j)."""
    if relu != 0 and s < 0.0:
        s = 0.0
    if ti.static(gated):
        if gate[i, j] <= 0.0:
            s = 0.0
    return s


@kernel
def _linear_blocked(x: ti.types.ndarray(), m: ti.types.ndarray(), y: ti.types.ndarray(), n: ti.i32, relu: ti.i32,
                    gate: ti.types.ndarray(), gated: ti.template(), major: ti.template(), rows: ti.template()):
    """Tiles of `rows` samples x 4 outputs."""
    ins, outs = _shape(m, major)
    full = n // rows
    for ib, jb in ti.ndrange(full, outs // 4):
        acc = ti.Matrix.zero(float, rows, 4)
        for k in range(ins):
            w = ti.Vector.zero(float, 4)
            for t in ti.static(range(4)):
                w[t] = _weight(m, k, jb * 4 + t, major)
            for a in ti.static(range(rows)):
                xa = x[ib * rows + a, k]
                for t in ti.static(range(4)):
                    acc[a, t] += w[t] * xa
        for a in ti.static(range(rows)):
            for t in ti.static(range(4)):
                i, j = ib * rows + a, jb * 4 + t
                y[i, j] = _activate(acc[a, t], i, j, relu, gate, gated)
    for r, j in ti.ndrange(n - full * rows, outs):  # the last n % rows samples
        i = full * rows + r
        s = 0.0
        for k in range(ins):
            s += _weight(m, k, j, major) * x[i, k]
        y[i, j] = _activate(s, i, j, relu, gate, gated)


@kernel
def _linear_wide(x: ti.types.ndarray(), m: ti.types.ndarray(), y: ti.types.ndarray(), n: ti.i32, relu: ti.i32,
                 gate: ti.types.ndarray(), gated: ti.template(), major: ti.template()):
    ins, outs = _shape(m, major)
    for i, j in ti.ndrange(n, outs):
        s = 0.0
        for k in range(ins):
            s += _weight(m, k, j, major) * x[i, k]
        y[i, j] = _activate(s, i, j, relu, gate, gated)


@kernel
def _linear_narrow(x: ti.types.ndarray(), m: ti.types.ndarray(), y: ti.types.ndarray(), n: ti.i32, relu: ti.i32,
                   gate: ti.types.ndarray(), gated: ti.template(), ins: ti.template(), major: ti.template()):
    outs = _shape(m, major)[1]
    for i in range(n):
        row = ti.Vector.zero(float, ins)
        for k in ti.static(range(ins)):
            row[k] = x[i, k]
        for j in range(outs):
            s = 0.0
            for k in ti.static(range(ins)):
                s += _weight(m, k, j, major) * row[k]
            y[i, j] = _activate(s, i, j, relu, gate, gated)


def linear_backward_weight(grad_y, x, grad_w, scratch, n: int, chunks: int, tiled: bool | None = None) -> None:
    """grad_w += sum_i grad_y[i]^T x[i].

    The samples are summed in `chunks` slices in parallel; each slice's partial sums go to its
    own rows of `scratch`, and after that loop has finished (Taichi runs a kernel's top-level
    loops one after the other) each weight adds up its `chunks` partials. No atomics. scratch
    holds at least outs * chunks * ins values.

    On a CPU (or with `tiled` False) each (output, slice) task sums its slice into a register
    vector as wide as the input (the width a compile-time constant, so it stays in registers:
    2-3x faster than accumulating in memory). On a GPU (or with `tiled`) each task owns a 4 x 4
    tile of the weights within a slice, with 16 accumulators fed by 8 loads a sample; the tasks
    next to each other share a slice, so a warp reads the same rows of grad_y and x at once.
    """
    if tiled is None:
        tiled = not on_cpu()
    ins = grad_w.shape[1]
    if tiled:
        linear_backward_weights([(grad_y, x, grad_w)], scratch, n, chunks)
    elif ins <= 32:
        _linear_backward_weight(grad_y, x, grad_w, scratch, n, chunks, ins)
    else:  # wider inputs in blocks of 32: more unrolling only costs compile time
        _linear_backward_weight_wide(grad_y, x, grad_w, scratch, n, chunks, 32, ins % 32 == 0)


def linear_backward_weights(layers: list, scratch, n: int, chunks: int) -> None:
    """linear_backward_weight (tiled) for several layers, (grad_y, x, grad_w) each, five a
    launch: the same sums in one kernel of two tasks instead of one kernel a layer. scratch
    holds at least the sum over the layers of outs * chunks * ins values."""
    for count, arrays in in_fives(*zip(*layers)):
        _weight_grads_five(*arrays, scratch, n, chunks, count)


@kernel
def _weight_grads_five(gy0: ti.types.ndarray(), gy1: ti.types.ndarray(), gy2: ti.types.ndarray(),
                       gy3: ti.types.ndarray(), gy4: ti.types.ndarray(), x0: ti.types.ndarray(),
                       x1: ti.types.ndarray(), x2: ti.types.ndarray(), x3: ti.types.ndarray(),
                       x4: ti.types.ndarray(), gw0: ti.types.ndarray(), gw1: ti.types.ndarray(),
                       gw2: ti.types.ndarray(), gw3: ti.types.ndarray(), gw4: ti.types.ndarray(),
                       scratch: ti.types.ndarray(), n: ti.i32, chunks: ti.i32, count: ti.template()):
    """The first `count` layers: one loop over every layer's (slice, 4 x 4 tile) tasks, each
    layer's partials in its own part of scratch; one over (part, weight), each part's slices
    summed; one over every layer's weights, its parts summed."""
    per = (n + chunks - 1) // chunks
    tasks = _tile_tasks(gw0, chunks)
    weights = gw0.shape[0] * gw0.shape[1]
    if ti.static(count > 1):
        tasks += _tile_tasks(gw1, chunks)
        weights += gw1.shape[0] * gw1.shape[1]
    if ti.static(count > 2):
        tasks += _tile_tasks(gw2, chunks)
        weights += gw2.shape[0] * gw2.shape[1]
    if ti.static(count > 3):
        tasks += _tile_tasks(gw3, chunks)
        weights += gw3.shape[0] * gw3.shape[1]
    if ti.static(count > 4):
        tasks += _tile_tasks(gw4, chunks)
        weights += gw4.shape[0] * gw4.shape[1]
    for e in range(tasks):
        at = _weight_tile(gy0, x0, gw0, scratch, e, ti.math.ivec2(0, 0), n, chunks, per)
        if ti.static(count > 1):
            at = _weight_tile(gy1, x1, gw1, scratch, e, at, n, chunks, per)
        if ti.static(count > 2):
            at = _weight_tile(gy2, x2, gw2, scratch, e, at, n, chunks, per)
        if ti.static(count > 3):
            at = _weight_tile(gy3, x3, gw3, scratch, e, at, n, chunks, per)
        if ti.static(count > 4):
            at = _weight_tile(gy4, x4, gw4, scratch, e, at, n, chunks, per)
    group = (chunks + SUM_PARTS - 1) // SUM_PARTS  # slices a part sums
    parts = (chunks + group - 1) // group
    for p, e in ti.ndrange(parts, weights):  # neighbouring tasks: neighbouring weights, one part
        at = _part_sum(gw0, scratch, e, ti.math.ivec2(0, 0), p, chunks, group)
        if ti.static(count > 1):
            at = _part_sum(gw1, scratch, e, at, p, chunks, group)
        if ti.static(count > 2):
            at = _part_sum(gw2, scratch, e, at, p, chunks, group)
        if ti.static(count > 3):
            at = _part_sum(gw3, scratch, e, at, p, chunks, group)
        if ti.static(count > 4):
            at = _part_sum(gw4, scratch, e, at, p, chunks, group)
    for e in range(weights):
        at = _weight_sum(gw0, scratch, e, ti.math.ivec2(0, 0), chunks, group)
        if ti.static(count > 1):
            at = _weight_sum(gw1, scratch, e, at, chunks, group)
        if ti.static(count > 2):
            at = _weight_sum(gw2, scratch, e, at, chunks, group)
        if ti.static(count > 3):
            at = _weight_sum(gw3, scratch, e, at, chunks, group)
        if ti.static(count > 4):
            at = _weight_sum(gw4, scratch, e, at, chunks, group)


@ti.func
def _tile_tasks(grad_w: ti.template(), chunks):
    return chunks * ((grad_w.shape[0] + 3) // 4) * ((grad_w.shape[1] + 3) // 4)


@ti.func
def _weight_tile(grad_y: ti.template(), x: ti.template(), grad_w: ti.template(), scratch: ti.template(), e,
                 at: ti.math.ivec2, n, chunks, per) -> ti.math.ivec2:
    """Task e of all the layers where it falls in this one: one 4 x 4 tile of the weights summed
    over one slice of the samples. `at` is (this layer's
    first task, its first place in scratch); returns the next layer's."""
    outs, ins = grad_w.shape[0], grad_w.shape[1]
    tiles_j, tiles_k = (outs + 3) // 4, (ins + 3) // 4
    size = chunks * tiles_j * tiles_k
    if at[0] <= e < at[0] + size:
        local = e - at[0]
        c, bj, bk = local // (tiles_j * tiles_k), (local // tiles_k) % tiles_j, local % tiles_k
        acc = ti.Matrix.zero(float, 4, 4)
        for i in range(c * per, ti.min((c + 1) * per, n)):
            g = ti.Vector.zero(float, 4)
            v = ti.Vector.zero(float, 4)
            for a in ti.static(range(4)):  # past the edge of a layer: a repeated column, never stored
                g[a] = grad_y[i, ti.min(bj * 4 + a, outs - 1)]
                v[a] = x[i, ti.min(bk * 4 + a, ins - 1)]
            for a in ti.static(range(4)):
                for b in ti.static(range(4)):
                    acc[a, b] += g[a] * v[b]
        for a in ti.static(range(4)):
            for b in ti.static(range(4)):
                j, k = bj * 4 + a, bk * 4 + b
                if j < outs and k < ins:
                    scratch[at[1] + (j * chunks + c) * ins + k] = acc[a, b]
    return ti.math.ivec2(at[0] + size, at[1] + outs * chunks * ins)


@ti.func
def _part_sum(grad_w: ti.template(), scratch: ti.template(), e, at: ti.math.ivec2, p, chunks, group) -> ti.math.ivec2:
    """For weight e of all the layers where it falls in this one: the partials of slices
    p * group to (p + 1) * group summed into the first of them; `at` as in _weight_tile,
    counting weights."""
    outs, ins = grad_w.shape[0], grad_w.shape[1]
    if at[0] <= e < at[0] + outs * ins:
        j, k = (e - at[0]) // ins, (e - at[0]) % ins
        first = p * group
        s = 0.0
        for c in range(first, ti.min(first + group, chunks)):
            s += scratch[at[1] + (j * chunks + c) * ins + k]
        scratch[at[1] + (j * chunks + first) * ins + k] = s
    return ti.math.ivec2(at[0] + outs * ins, at[1] + outs * chunks * ins)


@ti.func
def _weight_sum(grad_w: ti.template(), scratch: ti.template(), e, at: ti.math.ivec2, chunks, group) -> ti.math.ivec2:
    """grad_w += the sum of its parts' sums (each in the first slice of its part), for weight e
    of all the layers where it falls in this one; `at` as in _part_sum."""
    outs, ins = grad_w.shape[0], grad_w.shape[1]
    if at[0] <= e < at[0] + outs * ins:
        j, k = (e - at[0]) // ins, (e - at[0]) % ins
        s = 0.0
        for q in range((chunks + group - 1) // group):
            s += scratch[at[1] + (j * chunks + q * group) * ins + k]
        grad_w[j, k] = grad_w[j, k] + s
    return ti.math.ivec2(at[0] + outs * ins, at[1] + outs * chunks * ins)


@kernel
def _linear_backward_weight(grad_y: ti.types.ndarray(), x: ti.types.ndarray(), grad_w: ti.types.ndarray(),
                            scratch: ti.types.ndarray(), n: ti.i32, chunks: ti.i32, ins: ti.template()):
    outs = grad_w.shape[0]
    per = (n + chunks - 1) // chunks
    for j, c in ti.ndrange(outs, chunks):
        acc = ti.Vector.zero(float, ins)
        for i in range(c * per, ti.min((c + 1) * per, n)):
            g = grad_y[i, j]
            if g != 0.0:
                for k in ti.static(range(ins)):
                    acc[k] += g * x[i, k]
        row = (j * chunks + c) * ins
        for k in ti.static(range(ins)):
            scratch[row + k] = acc[k]
    _sum_slices(scratch, grad_w, chunks)


@kernel
def _linear_backward_weight_wide(grad_y: ti.types.ndarray(), x: ti.types.ndarray(), grad_w: ti.types.ndarray(),
                                 scratch: ti.types.ndarray(), n: ti.i32, chunks: ti.i32, width: ti.template(),
                                 exact: ti.template()):
    """One task per (output, block of `width` inputs, slice); `exact`: the blocks tile the
    input, no bounds check."""
    outs, ins = grad_w.shape[0], grad_w.shape[1]
    blocks = (ins + width - 1) // width
    per = (n + chunks - 1) // chunks
    for j, b, c in ti.ndrange(outs, blocks, chunks):
        acc = ti.Vector.zero(float, width)
        first = b * width
        for i in range(c * per, ti.min((c + 1) * per, n)):
            g = grad_y[i, j]
            if g != 0.0:
                for k in ti.static(range(width)):
                    if ti.static(exact):
                        acc[k] += g * x[i, first + k]
                    elif first + k < ins:
                        acc[k] += g * x[i, first + k]
        row = (j * chunks + c) * ins + first
        for k in ti.static(range(width)):
            if ti.static(exact):
                scratch[row + k] = acc[k]
            elif first + k < ins:
                scratch[row + k] = acc[k]
    _sum_slices(scratch, grad_w, chunks)


@ti.func
def _sum_slices(scratch: ti.template(), grad_w: ti.template(), chunks: ti.i32):
    """grad_w += the sum over slices of the partials in scratch (a top-level loop of its own:
    Taichi runs a kernel's top-level loops one after the other)."""
    for j, k in ti.ndrange(grad_w.shape[0], grad_w.shape[1]):
        s = 0.0
        for c in range(chunks):
            s += scratch[(j * chunks + c) * grad_w.shape[1] + k]
        grad_w[j, k] = grad_w[j, k] + s


def transpose_all(weights: list, transposed: list) -> None:
    """transposed[i] = weights[i]^T for every layer, five layers a launch: the copies a GPU's
    forward reads, refreshed before every forward, take one launch instead of one a layer."""
    for count, arrays in in_fives(weights, transposed):
        _transpose_five(*arrays, count)


@kernel
def _transpose_five(w0: ti.types.ndarray(), w1: ti.types.ndarray(), w2: ti.types.ndarray(),
                    w3: ti.types.ndarray(), w4: ti.types.ndarray(), t0: ti.types.ndarray(),
                    t1: ti.types.ndarray(), t2: ti.types.ndarray(), t3: ti.types.ndarray(),
                    t4: ti.types.ndarray(), count: ti.template()):
    """The first `count` pairs, in one loop over all their entries (one task on a GPU)."""
    total = w0.shape[0] * w0.shape[1]
    if ti.static(count > 1):
        total += w1.shape[0] * w1.shape[1]
    if ti.static(count > 2):
        total += w2.shape[0] * w2.shape[1]
    if ti.static(count > 3):
        total += w3.shape[0] * w3.shape[1]
    if ti.static(count > 4):
        total += w4.shape[0] * w4.shape[1]
    for e in range(total):
        first = _transpose_entry(w0, t0, e, 0)
        if ti.static(count > 1):
            first = _transpose_entry(w1, t1, e, first)
        if ti.static(count > 2):
            first = _transpose_entry(w2, t2, e, first)
        if ti.static(count > 3):
            first = _transpose_entry(w3, t3, e, first)
        if ti.static(count > 4):
            first = _transpose_entry(w4, t4, e, first)


@ti.func
def _transpose_entry(w: ti.template(), t: ti.template(), e, first):
    """t[k, j] = w[j, k] where entry e of all the layers falls in this one (its entries
    numbered from `first`); returns the first entry of the next layer."""
    size = w.shape[0] * w.shape[1]
    if first <= e < first + size:
        j, k = (e - first) // w.shape[1], (e - first) % w.shape[1]
        t[k, j] = w[j, k]
    return first + size
