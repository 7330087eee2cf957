"""The training's ray marcher and ray generator: every ray's samples packed into a range of its
own, at the steps that fall in occupied cells, in order along the ray; rays cut short when the
buffers are full; pixels taken from the device's order; the jitter hash uniform and repeatable."""

import numpy as np
import pytest
from conftest import PLAIN_TRAINING

ti = pytest.importorskip("taichi")


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    ti.init(arch=ti.cpu, offline_cache=True, log_level=ti.WARN)
    yield


def nd(values, dtype=None):
    values = np.asarray(values)
    dtype = dtype or (ti.f32 if values.dtype.kind == "f" else ti.i32)
    a = ti.ndarray(dtype, shape=values.shape)
    a.from_numpy(values.astype(np.float32 if dtype == ti.f32 else np.int32 if dtype == ti.i32 else np.uint8))
    return a


def march(origins, dirs, occ, step, jitter, capacity, max_per_ray=1000, ordered=False):
    """The GPU's packing (one kernel, an atomic counter) or, `ordered`, the CPU's (count, scan,
    write)."""
    from kernels.nerf import march as m

    r = len(origins)
    starts, counts = nd(np.zeros(r, np.int32)), nd(np.zeros(r, np.int32))
    points, sdirs = nd(np.zeros((capacity, 3), np.float32)), nd(np.zeros((capacity, 3), np.float32))
    delta, ts, total = nd(np.zeros(capacity, np.float32)), nd(np.zeros(capacity, np.float32)), nd(np.zeros(1, np.int32))
    lo, hi = ti.math.vec3(0, 0, 0), ti.math.vec3(1, 1, 1)
    o, d, occ, jit = nd(origins), nd(dirs), nd(occ, ti.u8), nd(jitter)
    if ordered:
        m.march_count(o, d, lo, hi, occ, step, jit, counts, r, max_per_ray)
        n = m.exclusive_scan(counts, starts, r, capacity)
        m.march_write(o, d, lo, hi, occ, step, jit, starts, counts, points, sdirs, delta, ts, r)
        assert np.array_equal(starts.to_numpy(), np.concatenate([[0], np.cumsum(counts.to_numpy())[:-1]]))
    else:
        offsets = nd(np.zeros((r, m.SEGMENTS), np.int32))
        n = m.march_samples(o, d, lo, hi, occ, step, jit, total, starts, counts, offsets, points, sdirs, delta, ts, r,
                            max_per_ray, capacity)
    return n, starts.to_numpy(), counts.to_numpy(), points.to_numpy(), ts.to_numpy()


@pytest.mark.parametrize("ordered", [False, True])
def test_every_ray_gets_the_steps_in_occupied_cells_in_a_range_of_its_own(ordered):
    rng = np.random.default_rng(0)
    occ = np.zeros((4, 4, 4), np.uint8)
    occ[1:3, :, :] = 1  # occupied: 0.25 <= x < 0.75
    r = 50
    origins = np.column_stack([np.full(r, -0.5), rng.uniform(0.05, 0.95, (r, 2))])
    dirs = np.tile([1.0, 0.0, 0.0], (r, 1))
    dirs[::7] = [-1.0, 0.0, 0.0]  # these miss the box
    jitter = rng.uniform(size=r)
    step = 0.01
    n, starts, counts, points, ts = march(origins, dirs, occ, step, jitter, capacity=10000, ordered=ordered)
    t = 0.5 + (jitter[:, None] + np.arange(200)) * step  # every step from the box's entry
    x = -0.5 + t
    expected = ((x >= 0.25) & (x < 0.75)).sum(1) * (dirs[:, 0] > 0)
    assert np.array_equal(counts, expected)
    assert n == expected.sum()
    order = np.argsort(starts)  # the ranges tile [0, n) without overlap, in whatever order
    assert np.array_equal(starts[order], np.concatenate([[0], np.cumsum(counts[order])[:-1]]))
    for k in np.flatnonzero(counts):
        seg = slice(starts[k], starts[k] + counts[k])
        assert np.all(np.diff(ts[seg]) > 0)
        assert np.all((points[seg, 0] >= 0.25 - 1e-5) & (points[seg, 0] < 0.75 + 1e-5))
        assert np.allclose(points[seg, 1:], origins[k, 1:])


@pytest.mark.parametrize("ordered", [False, True])
def test_oblique_rays_skip_empty_cells_yet_keep_every_occupied_step(ordered):
    """Jumping over empty cells lands on the same steps as stepping one by one (brute force in
    numpy; a step within float rounding of a cell face may fall either side)."""
    rng = np.random.default_rng(3)
    occ = (rng.uniform(size=(8, 8, 8)) < 0.3).astype(np.uint8)
    r, step = 64, 0.007
    origins = rng.uniform(-0.5, 1.5, (r, 3))
    dirs = rng.uniform(0.2, 0.8, (r, 3)) - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    jitter = rng.uniform(size=r)
    n, starts, counts, _, ts = march(origins, dirs, occ, step, jitter, capacity=100000, ordered=ordered)
    expected, agree = 0, 0
    for k in range(r):
        inv = 1 / dirs[k]
        a, b = (0 - origins[k]) * inv, (1 - origins[k]) * inv
        t_in, t_out = max(0.0, np.minimum(a, b).max()), np.maximum(a, b).min()
        t = t_in + (jitter[k] + np.arange(int((t_out - t_in) / step) + 2)) * step
        t = t[t < t_out]
        cells = np.clip(np.floor((origins[k] + t[:, None] * dirs[k]) * 8).astype(int), 0, 7)
        want = t[occ[cells[:, 0], cells[:, 1], cells[:, 2]] > 0]
        got = ts[starts[k]:starts[k] + counts[k]]
        expected += len(want)
        agree += sum(np.isclose(got, w, atol=1e-5).any() for w in want)
    assert expected > 500 and n >= expected - 3 and agree >= expected - 3
    from kernels.nerf import march as m  # the count alone (rendering sizes its batches by it) agrees exactly

    alone = nd(np.zeros(r, np.int32))
    m.march_count(nd(origins), nd(dirs), ti.math.vec3(0, 0, 0), ti.math.vec3(1, 1, 1), nd(occ, ti.u8), step,
                  nd(jitter), alone, r, 1000)
    assert np.array_equal(alone.to_numpy(), counts)


@pytest.mark.parametrize("ordered", [False, True])
def test_rays_that_do_not_fit_are_cut_short(ordered):
    occ = np.ones((2, 2, 2), np.uint8)
    r = 8
    origins = np.column_stack([np.full(r, -0.5), np.linspace(0.1, 0.9, r), np.full(r, 0.5)])
    dirs = np.tile([1.0, 0.0, 0.0], (r, 1))
    n, starts, counts, _, _ = march(origins, dirs, occ, 0.01, np.full(r, 0.5), capacity=250, ordered=ordered)
    assert n == 250 and counts.sum() == 250  # 8 rays of 100 samples into 250 places
    assert sorted(counts)[-2:] == [100, 100] and (counts == 0).sum() == 5


def test_pixels_come_from_the_order_and_the_jitter_is_a_repeatable_uniform_hash():
    from kernels.nerf import rays

    rng = np.random.default_rng(1)
    n_img, h, w, r = 3, 4, 5, 4096
    images = rng.uniform(size=(n_img, h, w, 3)).astype(np.float32)
    c2w = np.tile(np.eye(4, dtype=np.float32), (n_img, 1, 1))
    intr = np.tile(np.float32([2.0, 2.0, 2.5, 2.0]), (n_img, 1))
    order = rng.integers(0, n_img * h * w, r + 10)
    origins, dirs, target, jitter = (nd(np.zeros(s, np.float32)) for s in ((r, 3), (r, 3), (r, 3), (r,)))

    def run(seed, step):
        rays.pixel_rays(nd(images), 1.0, nd(c2w), nd(intr), nd(order), 10, origins, dirs, target, jitter, seed, step, r,
                        0.0)
        return jitter.to_numpy()

    first = run(0, 1)
    flat = order[10:10 + r]
    assert np.array_equal(target.to_numpy(), images.reshape(-1, 3)[flat])
    assert np.array_equal(run(0, 1), first)
    assert not np.array_equal(run(0, 2), first) and not np.array_equal(run(1, 1), first)
    assert first.min() >= 0 and first.max() < 1
    assert np.histogram(first, 8, (0, 1))[0].min() > r / 8 * 0.8  # about uniform
    codes = np.round(images * 255)  # 8-bit images: the bytes and their scale
    rays.pixel_rays(nd(codes, ti.u8), 1 / 255, nd(c2w), nd(intr), nd(order), 10, origins, dirs, target, jitter, 0, 1, r,
                    0.0)
    assert np.allclose(target.to_numpy(), codes.reshape(-1, 3)[flat] / 255, atol=1e-7)
    # A near plane moves each origin along its own unit direction, from the camera's centre.
    c2w[:, :3, 3] = [0.1, -0.2, 0.3]
    rays.pixel_rays(nd(images), 1.0, nd(c2w), nd(intr), nd(order), 10, origins, dirs, target, jitter, 0, 1, r, 0.25)
    d = dirs.to_numpy()
    assert np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-6)
    assert np.allclose(origins.to_numpy(), np.float32([0.1, -0.2, 0.3]) + 0.25 * d, atol=1e-6)


def test_eight_bit_images_stay_on_the_device_as_bytes():
    from pipeline.nerf.field import FieldConfig
    from pipeline.nerf.trainer import TrainConfig, Trainer, Views

    rng = np.random.default_rng(2)
    c2w = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    intr = np.tile(np.float32([8.0, 8.0, 4.0, 3.0]), (2, 1))
    box = np.array([[-1, -1, -1], [1, 1, 1]], np.float64)
    cfg, field = TrainConfig(target_samples=1024, max_rays=512, **PLAIN_TRAINING), FieldConfig(levels=2, log2_table=8, max_resolution=32)
    codes = rng.integers(0, 256, (2, 6, 8, 3))
    eight_bit = Trainer(field, cfg, Views((codes / 255).astype(np.float32), c2w, intr), box)
    assert eight_bit.images.dtype == ti.u8 and np.array_equal(eight_bit.images.to_numpy(), codes)
    floats = Trainer(field, cfg, Views(rng.uniform(size=(2, 6, 8, 3)).astype(np.float32), c2w, intr), box)
    assert floats.images.dtype == ti.f32


@pytest.mark.slow
def test_a_near_plane_keeps_every_training_sample_that_far_from_its_camera():
    from pipeline.nerf.field import FieldConfig
    from pipeline.nerf.trainer import TrainConfig, Trainer, Views

    rng = np.random.default_rng(3)
    # Two cameras 3 units from the centre of a box of half-width 1, looking at it along -z and -x.
    c2w = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    c2w[0, :3, 3] = [0, 0, 3]
    c2w[1, :3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    c2w[1, :3, 3] = [3, 0, 0]
    intr = np.tile(np.float32([8.0, 8.0, 4.0, 3.0]), (2, 1))
    box = np.array([[-1, -1, -1], [1, 1, 1]], np.float64)
    field = FieldConfig(levels=2, log2_table=8, max_resolution=32)
    views = Views(rng.uniform(size=(2, 6, 8, 3)).astype(np.float32), c2w, intr)
    for near, nearest in ((0.0, 2.0), (0.8, 2.4)):  # the box's near face; 0.8 of the cameras' distance
        trainer = Trainer(field, TrainConfig(target_samples=4096, max_rays=512, **dict(PLAIN_TRAINING, near_plane=near)), views, box)
        k = trainer.n_rays  # this step's rays (the next step's count adapts)
        trainer.step()
        starts, counts = trainer.starts.to_numpy()[:k], trainer.counts.to_numpy()[:k]
        dirs = trainer.dirs.to_numpy()[:k]
        cams = trainer.origins.to_numpy()[:k] - near * 3 * dirs  # back along each ray to its camera
        gap = np.minimum(np.linalg.norm(cams - c2w[0, :3, 3], axis=1), np.linalg.norm(cams - c2w[1, :3, 3], axis=1))
        used = counts > 0
        assert used.sum() >= 10 and gap[used].max() < 1e-4  # (1.5 mm steps: the buffers hold a few dozen rays)
        points = trainer.points.to_numpy() * 2 - 1  # box-normalised to world
        dist = [np.linalg.norm(points[starts[r]:starts[r] + counts[r]] - cams[r], axis=1).min() for r in np.flatnonzero(used)]
        assert nearest - 1e-3 <= min(dist) < nearest + 0.05


def test_a_rendered_distance_is_from_the_camera_whatever_the_near_plane():
    from pipeline.nerf.field import FieldConfig
    from pipeline.nerf.trainer import TrainConfig, Trainer, Views

    rng = np.random.default_rng(4)
    c2w = np.eye(4, dtype=np.float32)[None].copy()
    c2w[0, :3, 3] = [0, 0, 3]  # 2 units from the box's near face
    intr = np.float32([[8.0, 8.0, 4.0, 3.0]])
    box = np.array([[-1, -1, -1], [1, 1, 1]], np.float64)
    field = FieldConfig(levels=2, log2_table=8, max_resolution=32)
    views = Views(rng.uniform(size=(1, 6, 8, 3)).astype(np.float32), c2w, intr)
    rendered = []
    for near in (0.0, 0.5):  # 1.5 units: short of the box, so both march the same space
        trainer = Trainer(field, TrainConfig(target_samples=4096, max_rays=512, step_size=0.01,
                                                       **dict(PLAIN_TRAINING, near_plane=near)),
                          views, box)
        rendered.append(trainer.render_view(c2w[0], intr[0], 8, 6))
    (_, far_dist, far_opacity), (_, near_dist, near_opacity) = rendered
    assert far_opacity.min() > 0.1 and np.allclose(near_opacity, far_opacity, atol=0.02)
    # Distance x opacity: its mean over the ray lies within the box, 2 to 4 units from the camera.
    assert (far_dist / far_opacity).min() > 2.0 and (far_dist / far_opacity).max() < 4.0
    assert np.allclose(near_dist, far_dist, atol=0.02 * 3)


@pytest.mark.parametrize("ordered", [False, True])
def test_a_ray_keeps_its_first_max_per_ray_steps(ordered):
    """The cap on a ray's samples keeps the steps nearest the camera, whatever the pieces the GPU's
    march cuts the ray into."""
    occ = np.ones((2, 2, 2), np.uint8)
    r = 6
    origins = np.column_stack([np.full(r, -0.5), np.linspace(0.1, 0.9, r), np.full(r, 0.5)])
    dirs = np.tile([1.0, 0.0, 0.0], (r, 1))
    for cap in (37, 100, 250):
        n, starts, counts, _, ts = march(origins, dirs, occ, 0.01, np.full(r, 0.5), capacity=5000, max_per_ray=cap,
                                         ordered=ordered)
        assert np.array_equal(counts, np.full(r, min(cap, 100)))
        for k in range(r):
            assert np.allclose(ts[starts[k]:starts[k] + counts[k]], 0.5 + (0.5 + np.arange(min(cap, 100))) * 0.01,
                               atol=1e-5)


@pytest.mark.parametrize("whole,distortion", [(False, False), (True, False), (False, True)])
def test_the_gpus_march_and_rendering_train_as_the_cpus_do(monkeypatch, whole, distortion):
    """The trainer's GPU path for marching and rendering (march_samples in pieces, an atomic
    counter; composite_train_pieces), run on the CPU, gives the CPU path's samples and losses;
    `whole`: the field's GPU path too (input-major layers, the tiled weight gradient summed in
    parts, the encoding's scatter in runs); `distortion`: with the capped distortion loss, a ray
    over many threads (capped_distortion_pieces, its loss read from the card when asked)."""
    import kernels.nerf.hashgrid as hashgrid_module
    import kernels.nerf.mlp as mlp_module
    import pipeline.nerf.field as field_module
    import pipeline.nerf.trainer as trainer_module
    from pipeline.nerf.field import FieldConfig
    from pipeline.nerf.trainer import TrainConfig, Trainer, Views

    rng = np.random.default_rng(4)
    n = 3
    c2w = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    c2w[:, :3, 3] = rng.uniform(-0.2, 0.2, (n, 3))
    c2w[:, 2, 3] += 3.0  # cameras 3 units back, looking down -z (OpenGL axes) at the box
    intr = np.tile(np.float32([16.0, 16.0, 8.0, 6.0]), (n, 1))
    images = rng.uniform(size=(n, 12, 16, 3)).astype(np.float32)
    box = np.array([[-1, -1, -1], [1, 1, 1]], np.float64)
    extras = dict(distortion=0.05, distortion_cap=0.3) if distortion else {}
    cfg = TrainConfig(target_samples=4096, max_rays=256, step_size=0.02, occupancy_cell=0.1, occupancy_every=2,
                      **dict(PLAIN_TRAINING, occupancy_warmup=4, **extras))
    field = FieldConfig(levels=2, log2_table=8, max_resolution=32, hidden=8)
    runs, distortions = {}, {}
    for gpu in (False, True):
        for module in (trainer_module,) + ((field_module, mlp_module, hashgrid_module) if whole else ()):
            monkeypatch.setattr(module, "on_cpu", lambda gpu=gpu: not gpu)
        t = Trainer(field, cfg, Views(images, c2w, intr), box)
        runs[gpu], distortions[gpu] = [], []
        for _ in range(8):
            runs[gpu].append(t.step())
            distortions[gpu].append(t.last_distortion)
    if distortion:
        assert distortions[False][0] > 0
        assert np.allclose(distortions[True], distortions[False], rtol=1e-3)
    cpu, gpu = np.array(runs[False]), np.array(runs[True])
    assert cpu[0, 1] > 1000 and np.array_equal(cpu[:, 1], gpu[:, 1])  # the same samples every step
    assert gpu[0, 0] == pytest.approx(cpu[0, 0], rel=1e-6)
    assert np.allclose(gpu[:, 0], cpu[:, 0], rtol=1e-3)


def _three_random_views(rng, w, h):
    """Three cameras 3 units back looking down -z at the box [-1, 1]^3, with noise images."""
    from pipeline.nerf.trainer import Views

    n = 3
    c2w = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    c2w[:, :3, 3] = rng.uniform(-0.2, 0.2, (n, 3))
    c2w[:, 2, 3] += 3.0
    intr = np.tile(np.float32([16.0, 16.0, w / 2, h / 2]), (n, 1))
    images = rng.uniform(size=(n, h, w, 3)).astype(np.float32)
    return Views(images, c2w, intr), np.array([[-1, -1, -1], [1, 1, 1]], np.float64)


@pytest.mark.parametrize("refine_poses", [False, True])
def test_a_seeded_training_on_the_cpu_comes_out_the_same_every_run(refine_poses):
    """Two trainings of one seed give the same field bit for bit: on a CPU the steps that add
    many rays into one place (the environment's gradient, the grid's mean density, the pose
    corrections' gradients) go in order."""
    from pipeline.nerf.field import FieldConfig
    from pipeline.nerf.trainer import TrainConfig, Trainer

    # With poses refined: rays enough a step (16 384 of 20 736 pixels), and steps enough, that the
    # two threads' additions into each view's sums interleave.
    views, box = _three_random_views(np.random.default_rng(6), 96, 72) if refine_poses else \
        _three_random_views(np.random.default_rng(6), 32, 24)
    cfg = TrainConfig(target_samples=8192 * (8 if refine_poses else 1), max_rays=2048 * (8 if refine_poses else 1),
                      step_size=0.02, occupancy_cell=0.1, occupancy_every=2,
                      refine_poses=refine_poses, pose_delay=0.0, pose_lr=1e-3,
                      **dict(PLAIN_TRAINING, occupancy_warmup=4))
    field = FieldConfig(levels=2, log2_table=8, max_resolution=32, hidden=8)
    states = []
    for _ in range(2):
        t = Trainer(field, cfg, views, box)
        for _ in range(30 if refine_poses else 12):
            t.step(want_loss=False)
        states.append({**t.field.state(), "env": t.params["env"].to_numpy(), "grid": t.density_grid.to_numpy(),
                       "poses": t.refined_c2w()})
    for name in states[0]:
        assert np.array_equal(states[0][name], states[1][name]), name


def test_a_rewarm_marches_every_cell_again_and_then_culls_anew():
    """With occupancy_rewarm, every cell is occupied again for occupancy_warmup steps every that
    fraction of the training (a culled cell gets no gradient, so a thin wall culled once could
    not come back); between rewarms the grid culls as before."""
    from pipeline.nerf.field import FieldConfig
    from pipeline.nerf.trainer import TrainConfig, Trainer

    views, box = _three_random_views(np.random.default_rng(2), 16, 12)
    field = FieldConfig(levels=2, log2_table=8, max_resolution=32, hidden=8)
    occupied = {}
    for rewarm in (0, 10):
        cfg = TrainConfig(iterations=22, target_samples=4096, max_rays=256, step_size=0.02, occupancy_cell=0.1,
                          occupancy_every=2, **dict(PLAIN_TRAINING, occupancy_warmup=4,
                                                    occupancy_rewarm=rewarm / 22))  # every 10 steps
        t = Trainer(field, cfg, views, box)
        occupied[rewarm] = []
        for _ in range(22):
            t.step(want_loss=False)
            occupied[rewarm].append(float(t.occupancy.to_numpy().mean()))
    never, again = np.array(occupied[0]), np.array(occupied[10])
    assert (never[:3] == 1).all() and (never[4:] < 1).all()  # culled from step 4 on, for good
    assert (again[:3] == 1).all() and (again[4:9] < 1).all()
    assert (again[9:13] == 1).all()  # steps 10-13: every cell marched again
    assert (again[13:] < 1).all()  # and culled anew from step 14; none starts at 20, 2 x 4 steps
    # before the end, so that the last bitfield is a culled one (the depth renderer marches it)
