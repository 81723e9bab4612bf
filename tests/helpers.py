"""Small scene builders shared by the tests."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rosejax import Camera, Gaussians
from rosejax.core.losses import weighted_l1
from rosejax.raster import capacity_for, render_with_capacity, required_capacity


def random_gaussians(n, seed=0, d=4, depth=(2.0, 4.0), spread=1.0, scale=(0.03, 0.2), dtype=jnp.float32):
    r = np.random.default_rng(seed)
    means = np.c_[r.uniform(-spread, spread, n), r.uniform(-0.8 * spread, 0.8 * spread, n), r.uniform(*depth, n)]
    return Gaussians(
        jnp.asarray(means, dtype),
        jnp.asarray(np.log(r.uniform(*scale, (n, 3))), dtype),
        jnp.asarray(r.normal(size=(n, 4)), dtype),
        jnp.asarray(r.normal(size=n), dtype),
        jnp.asarray(r.uniform(size=(n, 3)), dtype),
        jnp.asarray(r.normal(size=(n, d)), dtype),
    )


def small_camera(width=33, height=21, f=40.0):
    return Camera(f, f * 1.05, (width - 1) / 2 + 0.3, (height - 1) / 2 - 0.4, width, height)


def tilted_pose():
    a = 0.05
    c, s = np.cos(a), np.sin(a)
    m = np.array([[c, 0, s, 0.03], [0, 1, 0, -0.02], [-s, 0, c, 0.1], [0, 0, 0, 1.0]])
    return jnp.asarray(m, jnp.float32)


# --- a plain Adam fit of a static map to posed views (a map for the tracking tests) ---

@dataclasses.dataclass(frozen=True)
class MapFitConfig:
    lr_means: float = 2e-4
    lr_log_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity_logits: float = 5e-2
    lr_colors: float = 5e-3
    lr_features: float = 1e-3
    w_depth: float = 0.2
    #: Gaussians more transparent than this are pruned
    prune_opacity: float = 0.005
    #: Gaussians larger than this fraction of their distance to the camera are pruned
    prune_relative_size: float = 0.2

    def learning_rates(self) -> dict[str, float]:
        return {f.name: getattr(self, f"lr_{f.name}") for f in dataclasses.fields(Gaussians)}


def mapping_loss(g, w2c, rgb, depth, static, camera: Camera, capacity: int, w_depth: float):
    out = render_with_capacity(g, w2c, camera, capacity=capacity)
    l_color = weighted_l1(out.color, rgb, static)
    l_depth = weighted_l1(out.depth, depth, static * (depth > 0))
    return l_color + w_depth * l_depth, out.overflow


def fit_map(g: Gaussians, views, camera: Camera, iters: int, cfg: MapFitConfig = MapFitConfig()) -> Gaussians:
    """Adam on every Gaussian field, cycling through ``views`` = [(w2c, rgb, depth, static)].

    The intersection buffer is sized for the initial map (x2) and doubles, with one
    re-compile, whenever a step reports overflow; that step is then redone.
    """
    labels = Gaussians(*(f.name for f in dataclasses.fields(Gaussians)))
    opt = optax.multi_transform({k: optax.adam(lr) for k, lr in cfg.learning_rates().items()}, labels)
    state = opt.init(g)
    cap = capacity_for(2 * max(int(required_capacity(g, v[0], camera)) for v in views))

    def make_step(capacity):
        @jax.jit
        def step(g, state, w2c, rgb, depth, static):
            (loss, overflow), grads = jax.value_and_grad(mapping_loss, has_aux=True)(
                g, w2c, rgb, depth, static, camera, capacity, cfg.w_depth)
            updates, state = opt.update(grads, state, g)
            return optax.apply_updates(g, updates), state, loss, overflow
        return step

    step = make_step(cap)
    it = 0
    while it < iters:
        w2c, rgb, depth, static = views[it % len(views)]
        new_g, new_state, loss, overflow = step(g, state, w2c, rgb, depth, static)
        if bool(overflow):
            cap *= 2
            step = make_step(cap)
            continue
        g, state = new_g, new_state
        it += 1
    return g
