"""Ray marching through the scene box with an occupancy grid: fixed steps (jittered per ray),
samples only where the grid is occupied, empty cells jumped over. Two ways to pack the rays'
samples: on a GPU one kernel in which each ray, marched in pieces by a thread each, counts its
samples, reserves their places with one atomic add and writes them (march_samples); on a CPU in
ray order, by count, a serial scan and a write (march_count, exclusive_scan, march_write). The
atomic packing trained the CPU's default scene to 0.2-0.4 dB less held-out PSNR in four runs out
of four, the ordered one not (benchmarks/history/gpu_speed.md, "The CPU path after these
changes"): the cause is not understood, so the CPU keeps the order.

Box: [box_min, box_max] in world units; samples carry box-normalised positions in [0, 1]^3 (the
field's input), the world-space step `delta` and distance `t`. occupancy (gx, gy, gz) uint8 over
the box. A ray gets at most `max_per_ray` samples; the packed arrays hold `capacity`.
"""

import taichi as ti

from kernels.launch import kernel


@ti.func
def box_span(o: ti.math.vec3, d: ti.math.vec3, lo: ti.math.vec3, hi: ti.math.vec3) -> ti.math.vec2:
    t0, t1 = 0.0, 1e10
    for k in ti.static(range(3)):
        inv = 1.0 / d[k] if ti.abs(d[k]) > 1e-12 else 1e12
        a = (lo[k] - o[k]) * inv
        b = (hi[k] - o[k]) * inv
        t0 = ti.max(t0, ti.min(a, b))
        t1 = ti.min(t1, ti.max(a, b))
    return ti.math.vec2(t0, t1)


@ti.func
def cell_of(occ: ti.template(), p: ti.math.vec3, lo: ti.math.vec3, hi: ti.math.vec3) -> ti.math.ivec3:
    """The occupancy cell holding world point p (clamped into the grid)."""
    g = ti.math.ivec3(occ.shape[0], occ.shape[1], occ.shape[2])
    u = (p - lo) / (hi - lo)
    return ti.math.clamp(ti.floor(u * g, ti.i32), 0, g - 1)


@ti.func
def occupied(occ: ti.template(), p: ti.math.vec3, lo: ti.math.vec3, hi: ti.math.vec3) -> ti.i32:
    c = cell_of(occ, p, lo, hi)
    return ti.i32(occ[c[0], c[1], c[2]])


@ti.func
def next_step(occ: ti.template(), o: ti.math.vec3, d: ti.math.vec3, t0: ti.f32, i: ti.i32, step: ti.f32,
              lo: ti.math.vec3, hi: ti.math.vec3):
    """(whether step i, at t0 + i step, lies in an occupied cell; the next step to look at). In
    an empty cell the march jumps to the first step past the cell's far side: the same steps
    as stepping one by one, without visiting each step of empty space."""
    c = cell_of(occ, o + (t0 + i * step) * d, lo, hi)
    hit = ti.i32(occ[c[0], c[1], c[2]])
    nxt = i + 1
    if hit == 0:
        size = (hi - lo) / ti.math.ivec3(occ.shape[0], occ.shape[1], occ.shape[2])
        t_exit = 1e10
        for k in ti.static(range(3)):
            if ti.abs(d[k]) > 1e-12:
                side = lo[k] + (c[k] + (1 if d[k] > 0 else 0)) * size[k]
                t_exit = ti.min(t_exit, (side - o[k]) / d[k])
        nxt = ti.max(nxt, ti.i32(ti.ceil((t_exit - t0) / step)))
    return hit, nxt


@ti.func
def ray_span(origins: ti.template(), dirs: ti.template(), jitter: ti.template(), r, step, box_min, box_max):
    """Ray r's origin, direction, first step (jittered) and where it leaves the box."""
    o = ti.math.vec3(origins[r, 0], origins[r, 1], origins[r, 2])
    d = ti.math.vec3(dirs[r, 0], dirs[r, 1], dirs[r, 2])
    span = box_span(o, d, box_min, box_max)
    return o, d, span[0] + jitter[r] * step, span[1]


@ti.func
def count_steps(occupancy: ti.template(), o, d, t0, t_end, a, b, step, box_min, box_max):
    """The occupied steps a <= i < b of a ray (those before t_end), empty cells jumped over."""
    n = 0
    i = a
    while i < b and t0 + i * step < t_end:
        hit, nxt = next_step(occupancy, o, d, t0, i, step, box_min, box_max)
        n += hit
        i = nxt
    return n


@ti.func
def count_samples(occupancy: ti.template(), o, d, t0, t_end, step, box_min, box_max, max_per_ray):
    """The occupied steps of a ray from t0 to t_end, at most max_per_ray."""
    return ti.min(count_steps(occupancy, o, d, t0, t_end, 0, 1 << 30, step, box_min, box_max), max_per_ray)


@kernel
def march_count(origins: ti.types.ndarray(), dirs: ti.types.ndarray(), box_min: ti.math.vec3,
                box_max: ti.math.vec3, occupancy: ti.types.ndarray(), step: ti.f32, jitter: ti.types.ndarray(),
                counts: ti.types.ndarray(), n_rays: ti.i32, max_per_ray: ti.i32):
    """The samples each ray would get from march_samples (the same steps), written to counts."""
    for r in range(n_rays):
        o, d, t0, t_end = ray_span(origins, dirs, jitter, r, step, box_min, box_max)
        n = count_samples(occupancy, o, d, t0, t_end, step, box_min, box_max, max_per_ray)
        counts[r] = n


@kernel
def exclusive_scan(counts: ti.types.ndarray(), starts: ti.types.ndarray(), n_rays: ti.i32, capacity: ti.i32) -> ti.i32:
    """starts = exclusive prefix sum of counts (serial: cheap on a CPU, 0.8 ms a step on a GPU);
    rays that do not fit in `capacity` are cut short. Returns the number of samples."""
    total = 0
    ti.loop_config(serialize=True)
    for r in range(n_rays):
        starts[r] = total
        c = ti.min(counts[r], capacity - total)
        counts[r] = c
        total += c
    return total


@kernel
def march_write(origins: ti.types.ndarray(), dirs: ti.types.ndarray(), box_min: ti.math.vec3,
                box_max: ti.math.vec3, occupancy: ti.types.ndarray(), step: ti.f32, jitter: ti.types.ndarray(),
                starts: ti.types.ndarray(), counts: ti.types.ndarray(), points: ti.types.ndarray(),
                sample_dirs: ti.types.ndarray(), delta: ti.types.ndarray(), ts: ti.types.ndarray(), n_rays: ti.i32):
    """The samples of each ray at starts[r], counts[r] of them (march_count, then exclusive_scan)."""
    for r in range(n_rays):
        o, d, t0, t_end = ray_span(origins, dirs, jitter, r, step, box_min, box_max)
        s = starts[r]
        write_samples(occupancy, o, d, t0, t_end, step, box_min, box_max, s, s + counts[r], points,
                      sample_dirs, delta, ts)


@ti.func
def write_samples(occupancy: ti.template(), o, d, t0, t_end, step, box_min, box_max, s, end, points: ti.template(),
                  sample_dirs: ti.template(), delta: ti.template(), ts: ti.template()):
    """Samples s .. end - 1 of a ray: its occupied steps from t0, in order."""
    write_steps(occupancy, o, d, t0, t_end, 0, 1 << 30, step, box_min, box_max, s, end, points, sample_dirs, delta,
                ts)


@ti.func
def write_steps(occupancy: ti.template(), o, d, t0, t_end, a, b, step, box_min, box_max, s, end,
                points: ti.template(), sample_dirs: ti.template(), delta: ti.template(), ts: ti.template()):
    """Samples s .. end - 1: the occupied steps a <= i < b of a ray (those before t_end), in order."""
    i = a
    extent = box_max - box_min
    while i < b and t0 + i * step < t_end and s < end:
        hit, nxt = next_step(occupancy, o, d, t0, i, step, box_min, box_max)
        if hit != 0:
            t = t0 + i * step
            u = (o + t * d - box_min) / extent
            for k in ti.static(range(3)):
                points[s, k] = ti.math.clamp(u[k], 0.0, 1.0)
                sample_dirs[s, k] = d[k]
            delta[s] = step
            ts[s] = t
            s += 1
        i = nxt


SEGMENTS = 16
"""Pieces each ray's march is cut into on a GPU (march_samples): one thread a piece."""


@ti.func
def segment_steps(t0, t_end, step, g: ti.i32, segments: ti.i32) -> ti.math.ivec2:
    """Steps [a, b) of piece g of a ray's march from t0 to t_end: equal pieces of its steps, the
    last one open-ended (the march stops at t_end; a rounded step count cannot lose the last)."""
    k = ti.i32(ti.max(ti.ceil((t_end - t0) / step), 0.0))
    length = ti.max((k + segments - 1) // segments, 1)
    b = (g + 1) * length
    if g == segments - 1:
        b = 1 << 30
    return ti.math.ivec2(g * length, b)


@kernel
def march_samples(origins: ti.types.ndarray(), dirs: ti.types.ndarray(), box_min: ti.math.vec3,
                  box_max: ti.math.vec3, occupancy: ti.types.ndarray(), step: ti.f32, jitter: ti.types.ndarray(),
                  total: ti.types.ndarray(), starts: ti.types.ndarray(), counts: ti.types.ndarray(),
                  offsets: ti.types.ndarray(), points: ti.types.ndarray(), sample_dirs: ti.types.ndarray(),
                  delta: ti.types.ndarray(), ts: ti.types.ndarray(), n_rays: ti.i32, max_per_ray: ti.i32,
                  capacity: ti.i32) -> ti.i32:
    """Each ray's march in SEGMENTS pieces, one thread a piece (one thread a ray left a GPU with
    a few thousand threads, each waiting on hundreds of dependent occupancy loads): every piece
    counts its samples into offsets (n_rays, SEGMENTS); each ray turns its pieces' counts into
    offsets and reserves its places in the packed arrays with one atomic add on `total` (a
    one-element counter); every piece writes its samples. A ray's samples are contiguous and in
    order; the rays' ranges come out in whatever order the threads reach the counter. A ray gets
    at most max_per_ray samples, and one that does not fit in `capacity` is cut short. Returns
    the number of samples written."""
    total[0] = 0  # top-level parts run in order: this, then each loop after the one before
    for r, g in ti.ndrange(n_rays, SEGMENTS):
        o, d, t0, t_end = ray_span(origins, dirs, jitter, r, step, box_min, box_max)
        ab = segment_steps(t0, t_end, step, g, SEGMENTS)
        offsets[r, g] = count_steps(occupancy, o, d, t0, t_end, ab[0], ab[1], step, box_min, box_max)
    for r in range(n_rays):
        n = 0
        for g in range(SEGMENTS):
            c = ti.min(offsets[r, g], max_per_ray - n)
            offsets[r, g] = n
            n += c
        s = ti.atomic_add(total[0], n)
        starts[r] = ti.min(s, capacity)
        counts[r] = ti.max(0, ti.min(n, capacity - s))
    for r, g in ti.ndrange(n_rays, SEGMENTS):
        o, d, t0, t_end = ray_span(origins, dirs, jitter, r, step, box_min, box_max)
        ab = segment_steps(t0, t_end, step, g, SEGMENTS)
        end = counts[r]
        if g + 1 < SEGMENTS:  # the next piece's place: its count was marched by another loop,
            # compiled apart, so a step within rounding of a cell face may count differently
            end = ti.min(end, offsets[r, g + 1])
        s = starts[r]
        write_steps(occupancy, o, d, t0, t_end, ab[0], ab[1], step, box_min, box_max, s + offsets[r, g], s + end,
                    points, sample_dirs, delta, ts)
    return ti.min(total[0], capacity)
