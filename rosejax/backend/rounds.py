"""The offline mask rounds' masker pass: motion masks recomputed against the refined map."""

from __future__ import annotations

import numpy as np

from rosejax.core.state import GaussianPool
from rosejax.core.types import Camera
from rosejax.frontend.masks import MaskConfig, MotionMasker
from rosejax.backend.views import map_views, mask_camera


def remask_with_map(frames, rgb_of, c2w: np.ndarray, keyframes, pool: GaussianPool, camera: Camera,
                    mcfg: MaskConfig, person=None) -> dict[int, np.ndarray]:
    """Motion masks recomputed, in frame order, by a fresh masker against the (refined) map
    rendered at the final poses ``c2w`` (N, 4, 4): its depth and colour drive the rigid-flow test,
    the long-term keyframes (``keyframes``) carry the rendered depth. The online masks were made
    against the map as it was at tracking time, with mover remnants and unfitted background.
    ``rgb_of(t)``: frame t at the working size (None: unreadable, skipped); ``person(rgb)``: the
    person segmenter or None. -> {frame: mask}."""
    masker = MotionMasker(np.asarray(camera.K, np.float64), (camera.width, camera.height), mcfg)
    kf = set(int(k) for k in keyframes)
    for t, w2c, d, c in map_views(frames, c2w, pool, mask_camera(camera, mcfg)):
        rgb = rgb_of(t)
        if rgb is None:
            continue
        masker(t, rgb, w2c, d, c, person(rgb) if person is not None else None)
        if t in kf:
            masker.add_keyframe(t, rgb, d, w2c)
    return dict(masker.masks)
