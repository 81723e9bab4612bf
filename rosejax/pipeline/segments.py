"""Map segments for the keyframe bundle adjustment: the keyframes split at each relocalisation
across a view change the flow could not bridge (``rosejax.frontend.reloc``; docs/design/reloc.md).

Why: the bundle adjustment matches each keyframe to the next ``ba.span`` ones by DIS flow. Across
such a relocalisation (TUM teddy with frames 80-119 cut: 35 cm and 27 degrees between the
keyframes either side) that flow is wrong, yet passes its checks with a few dozen observations,
and the adjustment then fits them: it tore the two halves of the trajectory apart (each kept its
shape, 2.1 and 0.7 cm ATE alone, at scales 1.27x apart: 38 cm ATE over both). The
relocalisation's pose already ties the halves together (PnP against the map: within 1.3 % of the
scene depth and 1 degree of the uncut run's pose). So each segment is adjusted alone, in its first
keyframe's frame, its gauge (that keyframe's pose, the scale of its longest baseline) held where
the online tracking put it. A relocalisation from flow (the camera came back near its last keyframe, e.g. after black
frames) splits nothing: its flow bridges the gap.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rosejax.errors import InputError
from rosejax.pipeline.records import KeyframeStore, RunState, invert

#: a segment with fewer keyframes than this keeps its online poses (a bundle adjustment needs 3)
MIN_SEGMENT_KEYFRAMES: int = 3
#: a segment is brought to the map's scale only on at least this many of its first keyframe's
#: adjusted points with the map's depth too (fewer: it keeps the adjusted scale). Small, since the
#: relocalised keyframe holds the map's depth only where the render agrees (TUM teddy cut: 2 % of
#: the pixels, 13 of the star's 400 points); a median of 10 still stands 4 outliers
MIN_SCALE_POINTS: int = 10


def scale_to_map(map_depth: np.ndarray, structure: list, frame: int) -> tuple[float, int] | None:
    """The factor that brings a segment's adjusted depths at its first keyframe ``frame`` to the
    map's depth there (``map_depth`` (H, W), 0: none): the median ratio over the keyframe's grid
    points that have both. -> (factor, points), or None with fewer than MIN_SCALE_POINTS.

    Why: a segment's adjustment holds its gauge where the online tracking put it, and after a
    relocalisation across a view change the tracking resumes on the little of the map's depth that
    agrees with the frame (TUM teddy cut at 80-119: 2 % of the pixels, within 0.2 % of the true
    depth) and then drifts in scale (to 0.5x by 40 frames on). The adjustment makes the segment
    consistent in itself (0.6 cm ATE alone) but keeps that drifted scale; the map's depth at the
    relocalised keyframe is the one measurement of the map's scale the segment has."""
    for ref, pts, z, good in structure:
        if ref != frame:
            continue
        h, w = map_depth.shape
        u, v = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.zeros(len(pts))
        d[inside] = map_depth[v[inside], u[inside]]
        both = good & inside & (d > 0) & (z > 0)
        if both.sum() < MIN_SCALE_POINTS:
            return None
        return float(np.median(d[both] / z[both])), int(both.sum())
    return None


def map_segments(s: RunState) -> list[list[int]]:
    """The keyframe store's slots, split before each keyframe that a relocalisation by ORB made."""
    cuts = {e["frame"] for e in s.front.relocalised if e.get("via") == "orb"}
    segments: list[list[int]] = [[]]
    for slot, k in enumerate(s.keyframes.frames):
        if k in cuts and segments[-1]:
            segments.append([])
        segments[-1].append(slot)
    return segments


def sub_store(store: KeyframeStore, slots: list[int]) -> KeyframeStore:
    """The store's keyframes at ``slots`` (as held: spilled ones stay on disk)."""
    if hasattr(store, "held"):
        return dataclasses.replace(store, held=tuple(store.held[i] for i in slots))
    return KeyframeStore(tuple(store.items[i] for i in slots))


def segmented_adjustment(ctx, s: RunState, adjust):
    """``adjust(ctx, s) -> (w2c (K, 4, 4), K, rms, n_obs, structure, stars)`` (the keyframe bundle
    adjustment) over each map segment alone, the results joined in keyframe order; a segment
    too short (or whose adjustment fails: logged) keeps its online poses."""
    segments = map_segments(s)
    if len(segments) == 1:
        return adjust(ctx, s)
    w2c = np.stack([invert(c) for c in s.kf_c2w()])
    K, sq, n_obs, structure, stars = np.asarray(s.camera.K, np.float64), 0.0, 0, [], []
    for seg in segments:
        frames = [s.keyframes.frames[i] for i in seg]
        if len(seg) < MIN_SEGMENT_KEYFRAMES:
            ctx.log(f"bundle adjustment: the map segment of keyframes {frames[0]}-{frames[-1]} is too short; "
                    "it keeps its online poses")
            continue
        # in its first keyframe's frame: the adjustment's gauge (the first pose, one translation
        # coordinate of the furthest) holds the scale only about the origin
        C0 = s.poses.c2w[frames[0]]
        poses = dataclasses.replace(s.poses, c2w=np.einsum("ij,njk->nik", invert(C0), s.poses.c2w))
        sub = dataclasses.replace(s, keyframes=sub_store(s.keyframes, seg), poses=poses)
        try:
            w2c_seg, K_seg, rms, n, st, stars_seg = adjust(ctx, sub)
        except InputError as err:
            ctx.log(f"warning: bundle adjustment of the map segment {frames[0]}-{frames[-1]} skipped: {err}")
            continue
        if seg is not segments[0]:  # it starts at a relocalised keyframe: bring it to the map's scale
            scaled = scale_to_map(s.keyframes.array(frames[0], "depth"), st, frames[0])
            if scaled is not None:
                f, n_pts = scaled
                w2c_seg = w2c_seg.copy()
                w2c_seg[:, :3, 3] *= f  # about its first keyframe's camera, the origin here
                st = [(ref, pts, z * f, good) for ref, pts, z, good in st]
                ctx.log(f"bundle adjustment: the map segment of keyframes {frames[0]}-{frames[-1]} scaled by {f:.3f} "
                        f"to the map's depth at keyframe {frames[0]} ({n_pts} points)")
        w2c[seg] = w2c_seg @ invert(C0)
        K = K_seg if seg is segments[0] else K
        sq, n_obs = sq + rms ** 2 * n, n_obs + n
        structure += st
        stars += stars_seg
    ctx.log(f"bundle adjustment in {len(segments)} map segments (split at relocalisations by ORB: keyframes "
            + ", ".join(str(s.keyframes.frames[seg[0]]) for seg in segments[1:]) + ")")
    if n_obs == 0:
        raise InputError("no map segment could be adjusted")
    return w2c, K, float(np.sqrt(sq / n_obs)), n_obs, structure, stars
