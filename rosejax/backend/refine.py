"""Final global refinement: the view poses, the focal length and the whole map, jointly, by Adam
through the renderer over a set of views — the keyframes, with their pseudo-depth, and
optionally the other tracked frames, by colour (paper Sec. "global refinement"; MonoGS's colour
refinement plus poses and intrinsics), optionally after 3DGS's opacity reset.

``refine_step`` is pure and jitted; ``refine_global`` is the host driver (deterministic
view order, buffer growth on overflow). The first view's pose is held fixed (it fixes
the world frame); the monocular scale is held by the pseudo-depth terms.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Shaped

from rosejax.config.schema import RefineSettings
from rosejax.core.lie import se3_exp
from rosejax.core.losses import weighted_l1
from rosejax.raster import render_with_capacity
from rosejax.core.step import StepParams
from rosejax.core.state import GaussianPool, renderable, without_features
from rosejax.core.types import Camera, Gaussians

#: the defaults of the config's ``refine`` section: the one source of RefineParams' defaults
_REFINE = RefineSettings()


@dataclasses.dataclass(frozen=True)
class RefineParams:
    step: StepParams = StepParams()
    lr_rotation: float = _REFINE.lr_rotation
    lr_translation: float = _REFINE.lr_translation  # in units of the scene's depth scale
    lr_focal: float = _REFINE.lr_focal  # on log f
    refine_poses: bool = _REFINE.poses
    refine_focal: bool = _REFINE.focal
    #: every opacity is clipped to at most this before the iterations (0: off), and Gaussians
    #: still below prune_opacity after them are removed: 3DGS's opacity reset, which clears the
    #: floaters that an online map accumulates
    #: (measured in docs/results.md)
    opacity_reset: float = _REFINE.opacity_reset
    prune_opacity: float = _REFINE.prune_opacity
    #: ... only in a refinement of at least this many iterations: the opacities need a few hundred
    #: steps to come back (10 iterations after a reset left a 30-frame test map empty)
    reset_min_iters: int = 300
    #: the pseudo-depth term's weight (None: the mapping step's, ``step.w_depth``)
    w_depth: float | None = None


#: the dtypes :func:`compact_view` stores (the views are the refinement's largest array): the colour
#: in 8 bits and the static weight in half precision (exact for the front end's uint8 / 255 images
#: and 0 / 1 masks, so the refinement is bit for bit the float32 one); depth and confidence stay
#: float32 (half precision moved the rounds' masks: teddy 0.49 -> 0.56 % masked). 13 bytes a
#: pixel, not 24.
VIEW_DTYPES: dict = {"rgb": jnp.uint8, "depth": jnp.float32, "confidence": jnp.float32, "static": jnp.float16}


#: uint8 -> its float32 value / 255, as numpy (and so the front end) computes it
U8_TO_UNIT: np.ndarray = np.arange(256, dtype=np.float32) / np.float32(255)


def compact_view(name: str, x: np.ndarray) -> np.ndarray:
    """One view's ``name`` image (host; rgb uint8, or float in [0, 1]) in ``VIEW_DTYPES[name]``."""
    x = np.asarray(x)
    if name == "rgb" and x.dtype != np.uint8:
        x = np.clip(np.rint(x * 255.0), 0, 255)
    return x.astype(VIEW_DTYPES[name])


class Views(eqx.Module):
    """The refinement's views, stacked (K, ...): depth / confidence 0 where a view has no
    pseudo-depth. Float arrays, or :func:`compact_view`'s dtypes (uint8 colour in 0..255);
    :meth:`at` gives view k in float32 either way."""

    rgb: Shaped[Array, "K H W 3"]
    depth: Shaped[Array, "K H W"]
    confidence: Shaped[Array, "K H W"]
    static: Shaped[Array, "K H W"]
    w2c: Float[Array, "K 4 4"]

    def at(self, k) -> tuple[Array, Array, Array, Array]:
        """View k in float32: (rgb (H, W, 3) in [0, 1], depth, confidence, static (H, W))."""
        rgb = self.rgb[k]
        # a table, not a division: XLA's float32 x / 255 differs from numpy's in the last bit
        rgb = jnp.asarray(U8_TO_UNIT)[rgb] if rgb.dtype == jnp.uint8 else rgb.astype(jnp.float32)
        return rgb, self.depth[k].astype(jnp.float32), self.confidence[k].astype(jnp.float32), \
            self.static[k].astype(jnp.float32)


class Unknowns(eqx.Module):
    pool: GaussianPool
    xi: Float[Array, "K 6"]  # left twists applied to Views.w2c
    log_focal: Float[Array, ""]  # added to log fx and log fy


def camera_of(camera: Camera, log_focal) -> Camera:
    s = jnp.exp(log_focal)
    return Camera(camera.fx * s, camera.fy * s, camera.cx, camera.cy, camera.width, camera.height)


def _loss(gaussians, xi, log_focal, active, camera, views: Views, k, capacity, w_depth):
    w2c = se3_exp(xi[k]) @ views.w2c[k]
    cam = camera_of(camera, log_focal)
    g = without_features(renderable(gaussians, active, w2c, cam))  # no feature term here
    out = render_with_capacity(g, w2c, cam, capacity=capacity)
    rgb, d, conf, st = views.at(k)
    l_color = weighted_l1(out.color, rgb, st)
    l_depth = weighted_l1(out.depth, d, st * conf * (d > 0))
    return l_color + w_depth * l_depth, out.overflow


def make_optimizer(params: RefineParams, depth_scale: float) -> optax.GradientTransformation:
    """Adam on the map (mapping rates; not the features, which the refinement does not render),
    the pose twists (per-DOF rates) and log f."""
    on = lambda flag: 1.0 if flag else 0.0  # noqa: E731 (a switched-off group gets zero steps)
    lr_pose = -on(params.refine_poses) * jnp.array([params.lr_translation * depth_scale] * 3 + [params.lr_rotation] * 3)
    # the refinement's loss renders no features (``without_features``): their gradient is zero, so
    # Adam would leave them as they are at the cost of 16 of the 30 floats per Gaussian it updates
    fields = {k: optax.set_to_zero() if k == "features" else optax.adam(lr)
              for k, lr in params.step.learning_rates().items()}
    labels = (Gaussians(*fields), "xi", "focal")
    return optax.multi_transform(
        {**fields, "xi": optax.chain(optax.scale_by_adam(), _per_dof_scale(lr_pose)),
         "focal": optax.chain(optax.scale_by_adam(), optax.scale(-params.lr_focal * on(params.refine_focal)))},
        labels)


def _per_dof_scale(scale: Float[Array, "6"]) -> optax.GradientTransformation:
    def update(updates, state, params=None):
        return jax.tree_util.tree_map(lambda u: u * scale, updates), state
    return optax.GradientTransformation(lambda _: optax.EmptyState(), update)


@functools.partial(jax.jit, static_argnames=("capacity", "w_depth", "opt"))
def refine_step(unknowns: Unknowns, opt_state, camera: Camera, views: Views, k, *, capacity: int, w_depth: float,
                opt: optax.GradientTransformation):
    """One Adam step on keyframe k. Returns (unknowns, opt_state, loss, overflow)."""
    pool = unknowns.pool
    (loss, overflow), grads = jax.value_and_grad(_loss, argnums=(0, 1, 2), has_aux=True)(
        pool.gaussians, unknowns.xi, unknowns.log_focal, pool.active, camera, views, k, capacity, w_depth)
    g_gauss, g_xi, g_f = grads
    g_xi = g_xi.at[0].set(0.0)  # the first keyframe fixes the world frame
    params = (pool.gaussians, unknowns.xi, unknowns.log_focal)
    updates, opt_state = opt.update((g_gauss, g_xi, g_f), opt_state, params)
    g, xi, lf = optax.apply_updates(params, updates)
    return Unknowns(pool.with_gaussians(g), xi, lf), opt_state, loss, overflow


def reset_opacity(pool: GaussianPool, ceiling: float) -> GaussianPool:
    """Every Gaussian's opacity clipped to at most ``ceiling`` (in (0, 1))."""
    g = pool.gaussians
    lim = float(np.log(ceiling / (1.0 - ceiling)))
    return pool.with_gaussians(eqx.tree_at(lambda x: x.opacity_logits, g, jnp.minimum(g.opacity_logits, lim)))


def refine_global(pool: GaussianPool, camera: Camera, views: Views, iters: int, depth_scale: float,
                  params: RefineParams = RefineParams(), seed: int = 0, log=None):
    """Run ``iters`` refinement steps cycling through the views in a shuffled (seeded) order.

    Returns (pool, refined w2c (K, 4, 4), refined camera, last losses).
    """
    n = views.w2c.shape[0]
    reset = params.opacity_reset > 0 and iters >= max(params.reset_min_iters, 1)
    if reset:
        pool = reset_opacity(pool, params.opacity_reset)
    unknowns = Unknowns(pool, jnp.zeros((n, 6), jnp.float32), jnp.float32(0.0))
    opt = make_optimizer(params, depth_scale)
    opt_state = opt.init((pool.gaussians, unknowns.xi, unknowns.log_focal))
    w_depth = float(params.step.w_depth if params.w_depth is None else params.w_depth)
    rng = np.random.default_rng(seed)
    order = np.concatenate([rng.permutation(n) for _ in range(-(-iters // n))] + [np.zeros(0, int)])[:iters]
    cap = params.step.capacity
    losses = []
    i = 0
    while i < iters:
        new, new_state, loss, overflow = refine_step(unknowns, opt_state, camera, views, jnp.int32(order[i]),
                                                     capacity=cap, w_depth=w_depth, opt=opt)
        if bool(overflow):
            cap *= 2
            continue
        unknowns, opt_state = new, new_state
        losses.append(float(loss))
        if log is not None and (i % 100 == 0 or i == iters - 1):
            log(f"refine {i:5d}/{iters}  loss {np.mean(losses[-n:]):.4f}")
        i += 1
    w2c = jax.vmap(lambda x, T: se3_exp(x) @ T)(unknowns.xi, views.w2c)
    pool = unknowns.pool
    if reset:
        keep = pool.active & (jax.nn.sigmoid(pool.gaussians.opacity_logits) >= params.prune_opacity)
        if log is not None:
            log(f"refine: {int(jnp.sum(pool.active) - jnp.sum(keep))} Gaussians below opacity {params.prune_opacity} "
                f"after the opacity reset removed")
        pool = pool.with_active(keep)
    return pool, np.asarray(w2c, np.float64), camera_of(camera, unknowns.log_focal), losses, cap
