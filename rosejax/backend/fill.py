"""Frame filling after the keyframe bundle adjustment: every other frame gets a motion-only PnP
against the adjusted points of its reference keyframe, observed through its flow from that
keyframe on the same grid (a joint adjustment of all frames let the short-baseline frames pull
the keyframes; see docs/design/backend.md)."""

from __future__ import annotations

import numpy as np

from rosejax.frontend.depth import lift_dense, pnp_points


def fill_frames(structure, extra_views: dict, rel: np.ndarray, kf_c2w: dict[int, np.ndarray], K: np.ndarray,
                width: int) -> dict[int, np.ndarray]:
    """Camera-to-world of the non-keyframes whose PnP succeeded.

    structure: [(keyframe, grid points (P, 2), depth (P,), good (P,) bool)] from the bundle
    adjustment; extra_views: keyframe -> [(frame, grid observations (P, 2), usable (P,) bool)];
    rel (N, 4, 4): each frame's pose relative to its keyframe at tracking time (the PnP start);
    kf_c2w: keyframe -> its adjusted camera-to-world; K (3, 3) the adjusted intrinsics."""
    from rosejax.backend.tracks import grid_index

    points = {ref: (pts, z, good) for ref, pts, z, good in structure}
    out: dict[int, np.ndarray] = {}
    for ref, views in extra_views.items():
        if ref not in points:
            continue
        pts, z, good = points[ref]
        idx = grid_index(pts, width)
        X = lift_dense(z, pts, K)[good]
        for f, obs, usable in views:
            sel = usable[idx[good]]
            g = pnp_points(X[sel], obs[idx[good]][sel].astype(np.float64), K, rel[f])
            if g.ok:
                out[f] = np.linalg.inv(g.T_rt @ np.linalg.inv(kf_c2w[ref]))
    return out
