"""The offline mask rounds' masker pass: motion masks recomputed against the refined map."""

from __future__ import annotations

import queue
import threading
from typing import Iterator

import numpy as np

from rosejax.core.state import GaussianPool
from rosejax.core.types import Camera
from rosejax.frontend import flow as flowmod
from rosejax.frontend.masks import MaskConfig, MotionMasker
from rosejax.frontend.masks.evidence import window_flows
from rosejax.frontend.masks.references import local_window
from rosejax.backend.views import map_views, mask_camera
from rosejax.geometry.epipolar import FundamentalMemo

#: frames the worker of :func:`ahead` may run ahead of the masker. Fixed: two keep it busy while
#: the masker works on one; more only hold more images
AHEAD: int = 2


def ahead(items: Iterator, depth: int = AHEAD) -> Iterator:
    """The items of ``items`` produced in a worker thread, at most ``depth`` ahead of the
    consumer: the pass's frame inputs (the map render, the decode, the person segmenter: C code
    that releases the GIL) overlap the masker's work on the frame before. The same items in the
    same order; an exception in the worker is raised in the consumer."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    done, stop = object(), threading.Event()

    def work():
        try:
            for item in items:
                if stop.is_set():
                    return
                q.put((True, item))
            q.put((True, done))
        except BaseException as err:  # handed to the consumer, which raises it
            q.put((False, err))

    worker = threading.Thread(target=work, name="rosejax-remask-inputs", daemon=True)
    worker.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        while worker.is_alive():  # unblock a worker waiting on a full queue, then let it end
            try:
                q.get(timeout=0.05)
            except queue.Empty:
                pass
        worker.join()


def remask_with_map(frames, rgb_of, c2w: np.ndarray, keyframes, pool: GaussianPool, camera: Camera,
                    mcfg: MaskConfig, person=None, fits: FundamentalMemo | None = None) -> dict[int, np.ndarray]:
    """Motion masks recomputed, in frame order, by a fresh masker against the (refined) map
    rendered at the final poses ``c2w`` (N, 4, 4): its depth and colour drive the rigid-flow test,
    the long-term keyframes (``keyframes``) carry the rendered depth. The online masks were made
    against the map as it was at tracking time, with mover remnants and unfitted background.
    ``rgb_of(t)``: frame t at the working size (None: unreadable, skipped); ``person(rgb)``: the
    person segmenter or None; ``fits``: the run's memo of F fits (the same frame pairs' flows as
    the online pass and the other rounds), or None. The renders, frames, person probabilities
    and window flows are made one or two frames ahead in a worker thread (:func:`ahead`).
    -> {frame: mask}."""
    masker = MotionMasker(np.asarray(camera.K, np.float64), (camera.width, camera.height), mcfg)
    kf = set(int(k) for k in keyframes)

    def inputs():
        # the worker follows the masker's window (MotionMasker.__call__: each masked frame joins
        # it, its window flows are what the next frame chains with) to make each frame's window
        # flows ahead; the masker checks that they were made for its own inputs
        dis, recent, prev, prev_flows = flowmod.make_dis(mcfg.flow_preset), [], None, {}
        for t, w2c, d, c in map_views(frames, c2w, pool, mask_camera(camera, mcfg)):
            rgb = rgb_of(t)
            if rgb is None:
                yield t, w2c, d, c, None, None, None
                continue
            window, chain = local_window(mcfg, recent, prev, prev_flows)
            wf = window_flows(mcfg, dis, t, rgb, window, chain, fits) if mcfg.enabled else None
            if wf is not None:
                recent = (recent + [(t, rgb, w2c)])[-max(mcfg.window, 1):]
                prev, prev_flows = t, {f: fl for (f, _, _), fl in zip(reversed(window), wf.flows)}
            yield t, w2c, d, c, rgb, person(rgb) if person is not None else None, wf

    for t, w2c, d, c, rgb, prob, wf in ahead(inputs()):
        if rgb is None:
            continue
        masker(t, rgb, w2c, d, c, prob, fits=fits, ahead=wf)
        if t in kf:
            masker.add_keyframe(t, rgb, d, w2c)
    return dict(masker.masks)
