"""The field's networks through kernels/nerf/mlp_shared.py (CUDA only), put into a NerfField from
outside, so that benchmarks/gpu.py can time whole training steps with them (`--mlp shared`)
while the train stage's own code stays as it is."""

import types


def use_shared_networks(field) -> None:
    """Make `field` (pipeline/nerf/field.NerfField) run its networks through mlp_shared: forward,
    and the backward's input chain and weight gradients (not for `inputs_only`, the frozen
    field's camera fitting, which keeps the field's own path)."""
    import taichi as ti

    from kernels.nerf import hashgrid, level_weights, mlp_shared
    from pipeline.nerf import field as F

    width, hidden = field.enc.shape[1], field.cfg.hidden
    count = mlp_shared.weight_count(width, hidden)
    field.partials = ti.ndarray(ti.f32, shape=(mlp_shared.blocks(field.max_samples), count))
    field.parts = ti.ndarray(ti.f32, shape=(mlp_shared.PARTS, count))
    own_forward, own_backward = field.forward, field.backward

    def forward(self, points, dirs, n):
        self._encode(points, n)
        p = self.params
        mlp_shared.forward(self.enc, dirs, p["density_w1"], p["density_w2"], p["color_w1"], p["color_w2"],
                           p["color_w3"], self.sigma, self.rgb, n, width, hidden, mlp_shared.BLOCK)
        self.shared_dirs = dirs  # the backward evaluates the networks again, from the same inputs
        return self.sigma, self.rgb

    def backward(self, points, grad_sigma, grad_rgb, n, density_clamp=15.0, inputs_only=False, grad_points=None,
                 grad_points_levels=None):
        if inputs_only:  # the field's own path, which reads the activations its own forward keeps
            own_forward(points, self.shared_dirs, n)
            return own_backward(points, grad_sigma, grad_rgb, n, density_clamp, inputs_only, grad_points,
                                grad_points_levels)
        p, g = self.params, self.grads
        mlp_shared.backward(grad_rgb, grad_sigma, self.enc, self.shared_dirs, p["density_w1"], p["density_w2"],
                            p["color_w1"], p["color_w2"], p["color_w3"], self.g_enc, self.partials, n, density_clamp,
                            width, hidden, mlp_shared.BLOCK)
        mlp_shared.reduce_partials(self.partials, self.parts, n, g["density_w1"], g["density_w2"], g["color_w1"],
                                   g["color_w2"], g["color_w3"])
        if self.level_weights is not None:
            level_weights.scale_levels(self.g_enc, self.level_weights, n, self.cfg.features)
        hashgrid.encode_backward(points, self.g_enc, self.resolution, self.grads["table"], n,
                                 table=self.params["table"], grad_points=grad_points,
                                 grad_points_levels=grad_points_levels)

    assert isinstance(field, F.NerfField) and not field.fused
    field.forward = types.MethodType(forward, field)
    field.backward = types.MethodType(backward, field)
