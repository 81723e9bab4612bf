"""The host-side state of a run, one owner per piece, as immutable values.

- :class:`KeyframeStore` owns every keyframe's image, pseudo-depth, confidence and static mask.
  The step's ring (``SlamState.keyframes``), the masker's long-term candidates and the carving
  window are fed from it; it holds them compactly, the older keyframes' arrays on disk
  (``rosejax.pipeline.kfstore``).
- :class:`Poses` owns the poses: camera-to-world of every frame, whether it was tracked, its
  reference keyframe and its pose relative to it. The front end writes it; the bundle adjustment
  and the refinement rewrite it (``reanchored`` keeps each frame on its reference keyframe).
- :class:`FrontEnd` owns what the frame-to-frame loop carries: the current reference keyframe, its
  pseudo-depth, the last frames (constant velocity), the exposure, the tracking-loss history, the
  bundle adjustment's non-keyframe observations, the carving window, and the lost frames and
  relocalisations.
- :class:`RunState` holds them with the step's pytree (``slam``), the motion masker and the
  output mask store. Stages take a RunState and return a new one (``dataclasses.replace``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from rosejax.core.state import SlamState
from rosejax.core.types import Camera
from rosejax.frontend.masks.store import MaskStore
from rosejax.pipeline.kfstore import Keyframe, KeyframeStore  # noqa: F401 (the store lives there)


def invert(T: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform inverse (host, float64)."""
    return np.linalg.inv(T)


@dataclass(frozen=True)
class Poses:
    c2w: np.ndarray  # (N, 4, 4) camera-to-world of every input frame (identity: not tracked)
    ok: np.ndarray  # (N,) bool: read and tracked
    ref: np.ndarray  # (N,) int: reference keyframe (-1: none)
    rel: np.ndarray  # (N, 4, 4) w2c_t @ c2w_ref at tracking time (identity for keyframes)

    @staticmethod
    def empty(n: int) -> Poses:
        return Poses(np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, bool), np.full(n, -1), np.tile(np.eye(4), (n, 1, 1)))

    def tracked(self) -> list[int]:
        return [int(t) for t in np.flatnonzero(self.ok)]

    def with_frame(self, t: int, w2c: np.ndarray, ref: int, ref_c2w: np.ndarray) -> Poses:
        """Frame t tracked at ``w2c`` against reference keyframe ``ref`` (c2w ``ref_c2w``);
        ref == t: t is a keyframe."""
        c2w, ok, refs, rel = self.c2w.copy(), self.ok.copy(), self.ref.copy(), self.rel.copy()
        c2w[t], ok[t], refs[t] = invert(w2c), True, ref
        rel[t] = np.eye(4) if ref == t else w2c @ ref_c2w
        return Poses(c2w, ok, refs, rel)

    def with_poses(self, poses: dict[int, np.ndarray]) -> Poses:
        """Frames given new camera-to-world poses (e.g. by the bundle adjustment)."""
        c2w = self.c2w.copy()
        for t, c in poses.items():
            c2w[t] = c
        return dataclasses.replace(self, c2w=c2w)

    def reanchored(self, keyframes: list[int], kf_c2w: np.ndarray) -> Poses:
        """Every tracked frame moved with its reference keyframe to the keyframes' new poses
        ``kf_c2w`` (K, 4, 4), keeping its relative pose."""
        slot = {k: s for s, k in enumerate(keyframes)}
        c2w = self.c2w.copy()
        for t in np.flatnonzero(self.ok):
            c2w[t] = invert(self.rel[t] @ invert(kf_c2w[slot[self.ref[t]]]))
        return dataclasses.replace(self, c2w=c2w)


@dataclass(frozen=True)
class FrontEnd:
    kf: int  # the reference keyframe of the next frame
    kf_pose: np.ndarray  # (4, 4) its camera-to-world at tracking time
    kf_depth: np.ndarray  # (H, W) its pseudo-depth
    kf_weight: np.ndarray  # (H, W) the depth filter's information (zero on its mask)
    prev: tuple[int, ...]  # the last two tracked frames (constant velocity)
    affine: np.ndarray  # (2,) exposure (log gain, bias) of the last step
    losses: tuple[float, ...] = ()  # the last finite tracking losses (online.LOSS_WINDOW)
    poor_since: int | None = None  # first frame of a run of alarming tracking losses
    failures: tuple[int, ...] = ()  # frames whose PnP failed
    #: keyframe -> ((frame, grid observations, usable), ...): the BA's non-keyframe observations
    extra_views: dict = field(default_factory=dict)
    carve_views: tuple = ()  # (w2c, carving depth) of the last keyframes
    carved: int = 0  # Gaussians removed by the online carving
    #: tracking loss (rosejax.frontend.reloc): the first frame of the current loss (None: tracking)
    lost_since: int | None = None
    lost: tuple[int, ...] = ()  # every frame the run lost: no pose, not masked, not mapped
    loss_events: tuple[dict, ...] = ()  # {frame, reason} of each loss
    relocalised: tuple[dict, ...] = ()  # {frame, keyframe, via, lost_from, lost_frames, inliers, zncc} per recovery
    sharpness: tuple[float, ...] = ()  # of the recent tracked frames (the blur test's reference)
    #: keyframe -> its global descriptor (reloc.global_descriptor), computed when a relocalisation first needs it
    reloc_descriptors: dict = field(default_factory=dict)


@dataclass(frozen=True)
class RunState:
    slam: SlamState  # the step's pytree: the Gaussian pool, the keyframe ring, exposure
    capacity: int  # the intersection buffer the step is compiled for (doubles on overflow)
    camera: Camera  # at the working resolution (refined by the back end)
    focal_source: str  # calibration / self-calibrated
    depth_scale: float  # the monocular gauge: typical scene depth
    keyframes: KeyframeStore
    poses: Poses
    front: FrontEnd | None
    masker: object  # rosejax.frontend.masks.MotionMasker: the online masks and their history
    #: frame -> (H, W) bool dynamic: the masks the run outputs (the masker's online masks, then
    #: the offline rounds'), held packed (a MaskStore: any mapping given is packed)
    masks: MaskStore = field(default_factory=MaskStore)
    mask_log: tuple = ()  # per-frame motion-mask statistics
    semantic: object = None  # (provider, frozen auto-encoder) or None
    feature_dim: int = 1
    refine_views: int = 0  # frames the last refinement fitted (for the log)

    def __post_init__(self):
        if not isinstance(self.masks, MaskStore):  # a long clip has one mask a frame: 1 bit a pixel
            object.__setattr__(self, "masks", MaskStore(self.masks))

    @property
    def pool(self):
        return self.slam.pool

    def with_pool(self, pool) -> RunState:
        import equinox as eqx

        return dataclasses.replace(self, slam=eqx.tree_at(lambda x: x.pool, self.slam, pool))

    def kf_c2w(self) -> np.ndarray:
        """(K, 4, 4) the keyframes' camera-to-world."""
        return self.poses.c2w[self.keyframes.frames]
