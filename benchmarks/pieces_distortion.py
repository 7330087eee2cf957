"""The capped distortion loss through kernels/nerf/capped_distortion_pieces.py (a ray's work over
many threads), put into a Trainer from outside, so that benchmarks/gpu.py can time whole
training steps with it (`--distortion-pieces`) while the train stage's own code stays as it is."""


def use_pieces_distortion(trainer) -> None:
    """Make `trainer` (pipeline/nerf/trainer.Trainer, on a GPU: its rendering runs
    composite_train_pieces, whose scratch this kernel reads) compute the capped distortion loss
    with capped_distortion_backward_pieces."""
    import math

    import numpy as np
    import taichi as ti

    from kernels.nerf import capped_distortion, capped_distortion_pieces, render
    from pipeline.nerf import trainer as T

    assert not T.on_cpu(), "the pieces kernel reads composite_train_pieces' scratch, which the CPU path does not fill"
    sums = ti.ndarray(ti.f32, shape=(trainer.ray_pieces.shape[0], render.PIECES + 1, 2))
    sums.from_numpy(np.zeros(sums.shape, np.float32))

    def pieces(sigma, delta, ts, starts, counts, grad_sigma, w, g, n_rays, t_stop, weight, cap):
        capped_distortion_pieces.capped_distortion_backward_pieces(
            sigma, delta, ts, starts, counts, trainer.ray_pieces, grad_sigma, w, g, sums, n_rays, weight, cap)
        return math.nan  # the loss waits for the card: capped_distortion_pieces.loss(sums, n_rays, weight)

    capped_distortion.capped_distortion_backward = pieces  # the trainer calls it through the module
