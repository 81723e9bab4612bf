"""The SLAM state: an immutable pytree with static shapes.

Gaussians live in fixed-capacity arrays with an ``active`` mask (inactive rows render nothing:
their opacity is forced below the 1/255 floor). Capacity grows by doubling on the host, which
costs one re-compile of the jitted step; nothing is ever dropped to make room. Keyframes live
in a fixed-size ring buffer.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from rosejax.core.constants import NEAR_PLANE
from rosejax.core.types import Camera, Gaussians

#: Gaussians are rendered when their centre is within this multiple of the half field of view
FRUSTUM_MARGIN: float = 1.3
#: opacity logit of inactive slots: sigmoid(-30) ~ 1e-13, far below the 1/255 alpha floor
INACTIVE_LOGIT: float = -30.0


class GaussianPool(eqx.Module):
    gaussians: Gaussians  # capacity M rows
    active: Bool[Array, " M"]
    #: frame index of the keyframe that spawned each Gaussian (-1: none): when a bundle
    #: adjustment moves that keyframe, its Gaussians move rigidly with it
    anchor: Int[Array, " M"]

    def with_gaussians(self, g: Gaussians) -> "GaussianPool":
        return GaussianPool(g, self.active, self.anchor)

    def with_active(self, active) -> "GaussianPool":
        return GaussianPool(self.gaussians, active, self.anchor)

    @property
    def capacity(self) -> int:
        return self.active.shape[0]

    def renderable(self, w2c=None, camera: Camera | None = None) -> Gaussians:
        """The Gaussians with inactive rows made invisible (and gradient-free).

        With a pose and camera, Gaussians whose centre lies outside the view frustum widened by
        FRUSTUM_MARGIN are hidden too: the EWA linearisation at the mean is meaningless for a
        centre far off-axis and close to the camera (a 2 cm Gaussian 5 cm beside the lens
        projects onto the whole image), which is why 3DGS limits the same ratio to 1.3.
        """
        return renderable(self.gaussians, self.active, w2c, camera)


def renderable(g: Gaussians, active, w2c=None, camera: Camera | None = None) -> Gaussians:
    """See :meth:`GaussianPool.renderable` (a function, for gradients w.r.t. ``g``)."""
    keep = active
    if w2c is not None:
        keep = keep & in_frustum(g.means, w2c, camera)
    logits = jnp.where(keep, g.opacity_logits, INACTIVE_LOGIT)
    return eqx.tree_at(lambda x: x.opacity_logits, g, logits)


def without_features(g: Gaussians) -> Gaussians:
    """``g`` with zero-width features, for renders that need no semantic channel: the compositor's
    cost grows with the channels it blends (20 -> 4 halved a forward + backward pass at 35k
    Gaussians, 320x240). Colour, depth and alpha are unchanged."""
    return eqx.tree_at(lambda x: x.features, g, g.features[:, :0])


def in_frustum(means: Float[Array, "M 3"], w2c: Float[Array, "4 4"], camera: Camera) -> Bool[Array, " M"]:
    """Centres in front of the camera and within FRUSTUM_MARGIN x the half field of view."""
    p = means @ w2c[:3, :3].T + w2c[:3, 3]
    z = jnp.maximum(p[:, 2], 1e-9)
    lim_x = FRUSTUM_MARGIN * 0.5 * camera.width / camera.fx
    lim_y = FRUSTUM_MARGIN * 0.5 * camera.height / camera.fy
    return (p[:, 2] > NEAR_PLANE) & (jnp.abs(p[:, 0] / z) <= lim_x) & (jnp.abs(p[:, 1] / z) <= lim_y)


def empty_pool(capacity: int, feature_dim: int) -> GaussianPool:
    z = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    g = Gaussians(z(capacity, 3), z(capacity, 3), jnp.tile(jnp.array([[1.0, 0, 0, 0]]), (capacity, 1)),
                  jnp.full((capacity,), INACTIVE_LOGIT), z(capacity, 3), z(capacity, feature_dim))
    return GaussianPool(g, jnp.zeros(capacity, bool), jnp.full(capacity, -1, jnp.int32))


def grow(pool: GaussianPool, min_capacity: int) -> GaussianPool:
    """Double the capacity until it holds ``min_capacity`` rows (host side; new rows inactive)."""
    cap = max(pool.capacity, 1)
    while cap < min_capacity:
        cap *= 2
    if cap == pool.capacity:
        return pool
    extra = empty_pool(cap - pool.capacity, pool.gaussians.features.shape[1])
    cat = lambda a, b: jnp.concatenate([a, b])  # noqa: E731
    return GaussianPool(jax.tree_util.tree_map(cat, pool.gaussians, extra.gaussians), cat(pool.active, extra.active),
                        cat(pool.anchor, extra.anchor))


@jax.jit
def insert_gaussians(pool: GaussianPool, new: Gaussians, n_new: Int[Array, ""], anchor=-1) -> GaussianPool:
    """Write the first ``n_new`` rows of ``new`` into the first free slots (stable order)."""
    free_rank = jnp.cumsum(~pool.active) - 1  # rank of each free slot
    src = jnp.where(~pool.active & (free_rank < n_new), free_rank, -1)  # row of `new` per slot
    take = src >= 0
    idx = jnp.maximum(src, 0)
    g = jax.tree_util.tree_map(
        lambda old, add: jnp.where(take.reshape((-1,) + (1,) * (old.ndim - 1)), add[idx], old), pool.gaussians, new)
    return GaussianPool(g, pool.active | take, jnp.where(take, jnp.int32(anchor), pool.anchor))


def add_gaussians(pool: GaussianPool, new: Gaussians, anchor: int = -1) -> GaussianPool:
    """Add Gaussians (spawned by keyframe ``anchor``, -1: none), doubling the capacity first when
    the free slots do not suffice."""
    n_new = new.count
    if n_new == 0:
        return pool
    n_active = int(jnp.sum(pool.active))
    pool = grow(pool, n_active + n_new)
    # pad `new` to a power of two so that insertion compiles for few distinct shapes; on the host
    # and device_put, since an eager jnp.concatenate (or jnp.asarray) compiles once per n_new
    pad = 1 << (n_new - 1).bit_length()
    padded = jax.tree_util.tree_map(
        lambda x: jax.device_put(np.concatenate([np.asarray(x), np.zeros((pad - n_new,) + x.shape[1:], x.dtype)])), new)
    return insert_gaussians(pool, padded, jnp.int32(n_new), jnp.int32(anchor))


def remove_gaussians(pool: GaussianPool, remove: Bool[Array, " M"]) -> GaussianPool:
    return pool.with_active(pool.active & ~remove)


class KeyframeRing(eqx.Module):
    """The last K keyframes. Slot ``head`` is written next; ``frame_ids`` is -1 for empty slots.

    ``occluded`` is the occlusion buffer (paper Sec. "occlusion-aware keyframes"): pixels of slot
    k, static in k, that a mover hides in a later keyframe (OR-accumulated by the step, reset
    when the slot is overwritten); ``occluded_area`` counts them per slot.
    """

    images: Float[Array, "K H W 3"]
    depths: Float[Array, "K H W"]  # pseudo-depth D~
    confidences: Float[Array, "K H W"]  # its confidence W
    masks: Bool[Array, "K H W"]  # motion mask, True = dynamic
    w2c: Float[Array, "K 4 4"]
    timestamps: Float[Array, " K"]
    frame_ids: Int[Array, " K"]
    head: Int[Array, ""]
    features: Float[Array, "K H W d"]  # low-dimensional semantic target (zeros: no provider)
    occluded: Bool[Array, "K H W"]
    occluded_area: Int[Array, " K"]  # sum of occluded over each slot

    @property
    def size(self) -> int:
        return self.frame_ids.shape[0]

    def with_occluded(self, occluded: Bool[Array, "K H W"]) -> KeyframeRing:
        return eqx.tree_at(lambda r: (r.occluded, r.occluded_area), self,
                           (occluded, jnp.sum(occluded, axis=(1, 2)).astype(jnp.int32)))


def empty_ring(size: int, width: int, height: int, feature_dim: int = 1) -> KeyframeRing:
    return KeyframeRing(
        images=jnp.zeros((size, height, width, 3), jnp.float32),
        depths=jnp.zeros((size, height, width), jnp.float32),
        confidences=jnp.zeros((size, height, width), jnp.float32),
        masks=jnp.zeros((size, height, width), bool),
        w2c=jnp.tile(jnp.eye(4, dtype=jnp.float32), (size, 1, 1)),
        timestamps=jnp.zeros(size, jnp.float32),
        frame_ids=jnp.full(size, -1, jnp.int32),
        head=jnp.int32(0),
        features=jnp.zeros((size, height, width, feature_dim), jnp.float32),
        occluded=jnp.zeros((size, height, width), bool),
        occluded_area=jnp.zeros(size, jnp.int32),
    )


@jax.jit
def push_keyframe(ring: KeyframeRing, image, depth, confidence, mask, w2c, timestamp, frame_id,
                  features=None) -> KeyframeRing:
    """Overwrite the oldest slot (pure; fits lax.scan). ``features`` (H, W, d) is the frame's
    semantic target (None: zeros); the slot's occlusion buffer starts empty."""
    h = ring.head
    features = jnp.zeros(ring.features.shape[1:], jnp.float32) if features is None else features
    return KeyframeRing(
        images=ring.images.at[h].set(image),
        depths=ring.depths.at[h].set(depth),
        confidences=ring.confidences.at[h].set(confidence),
        masks=ring.masks.at[h].set(mask),
        w2c=ring.w2c.at[h].set(w2c),
        timestamps=ring.timestamps.at[h].set(timestamp),
        frame_ids=ring.frame_ids.at[h].set(frame_id),
        head=(h + 1) % ring.size,
        features=ring.features.at[h].set(features),
        occluded=ring.occluded.at[h].set(False),
        occluded_area=ring.occluded_area.at[h].set(0),
    )


class SlamState(eqx.Module):
    pool: GaussianPool
    camera: Camera
    w2c: Float[Array, "F 4 4"]  # every frame of the sequence (rows past n_frames unused)
    affine: Float[Array, "F 2"]  # per-frame exposure (log gain, bias)
    keyframes: KeyframeRing
    n_frames: Int[Array, ""]
    depth_scale: Float[Array, ""]  # typical scene depth (the monocular gauge): sets tracking step sizes


def init_state(camera: Camera, n_frames: int, ring_size: int, feature_dim: int, capacity: int = 1 << 14,
               depth_scale: float = 1.0) -> SlamState:
    return SlamState(
        pool=empty_pool(capacity, feature_dim),
        camera=camera,
        w2c=jnp.tile(jnp.eye(4, dtype=jnp.float32), (n_frames, 1, 1)),
        affine=jnp.zeros((n_frames, 2), jnp.float32),
        keyframes=empty_ring(ring_size, camera.width, camera.height, feature_dim),
        n_frames=jnp.int32(0),
        depth_scale=jnp.float32(depth_scale),
    )


def ring_order(ring: KeyframeRing) -> np.ndarray:
    """Slot indices of the filled keyframes, oldest first (host helper)."""
    ids = np.asarray(ring.frame_ids)
    slots = [int(s) for s in np.argsort(ids, kind="stable") if ids[s] >= 0]
    return np.asarray(slots, int)
