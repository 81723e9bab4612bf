"""Person segments from the MediaPipe selfie segmenter (one 0.25 MB TFLite file run by cv2.dnn).

A foreground model, not class-aware and not a motion detector: the masker uses its segments as
the extent of a person, and only the motion evidence inside a segment decides whether it is
masked (``rosejax.frontend.masks.objects.person_segments``). The model file comes from the
mediapipe 0.10.21 wheel through :mod:`rosejax.models` (never a model hub).
"""

from __future__ import annotations

import os

import cv2
import numpy as np
from jaxtyping import Float, UInt8

#: the network's input side (NCHW 1x3x256x256, RGB / 255) and output (1x1x256x256 probability)
SELFIE_SIDE: int = 256


class PersonSegmenter:
    """``segmenter(rgb (H, W, 3) uint8) -> (H, W) float32``: the probability that a pixel is on a
    person. ``model_path``: the selfie_segmentation.tflite file."""

    name = "selfie"

    def __init__(self, model_path: str | os.PathLike):
        self.model_path = str(model_path)
        self._net = cv2.dnn.readNetFromTFLite(self.model_path)

    def __call__(self, rgb: UInt8[np.ndarray, "H W 3"]) -> Float[np.ndarray, "H W"]:
        h, w = rgb.shape[:2]
        x = cv2.resize(rgb, (SELFIE_SIDE, SELFIE_SIDE), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        self._net.setInput(np.ascontiguousarray(x.transpose(2, 0, 1)[None]))
        p = self._net.forward().reshape(SELFIE_SIDE, SELFIE_SIDE)
        return np.clip(cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR), 0.0, 1.0).astype(np.float32)


def make_person_segmenter(log=None) -> PersonSegmenter | None:
    """The selfie segmenter, its model fetched once into the cache; None (and one warning line
    to ``log``) when the model can't be had or read: the masker then uses colour segments only."""
    from rosejax.models import model_path

    if not hasattr(cv2.dnn, "readNetFromTFLite"):  # OpenCV's TFLite importer is newer than 4.8
        if log is not None:
            log(f"warning: OpenCV {cv2.__version__} reads no TFLite models; person segments off "
                f"(pip install -U opencv-python-headless)")
        return None
    path = model_path("selfie", log=log)
    if path is None:
        return None
    try:
        return PersonSegmenter(path)
    except cv2.error as err:
        if log is not None:
            log(f"warning: {path}: cv2.dnn can't read it ({str(err).strip().splitlines()[-1][:80]}); "
                f"person segments off")
        return None
