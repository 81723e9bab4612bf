"""Render quality: PSNR and SSIM (scikit-image), optionally restricted to a mask.

- ``data_range``: 255 for uint8 images, 1.0 for float images, unless given.
- PSNR inside a mask: the mean squared error over the masked pixels (all channels) only.
- SSIM: ``skimage.metrics.structural_similarity`` with the usual setting of the 3DGS / SLAM
  literature (Wang et al. 2004): an 11x11 Gaussian window of sigma 1.5, population covariances,
  colour channels averaged. Inside a mask: the mean of the SSIM map over the masked pixels
  (the windows still see the surrounding pixels), leaving out a 5-pixel border as skimage's own
  mean does, so that an all-True mask gives exactly the unmasked value.
"""

from __future__ import annotations

import numpy as np
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from rosejax.errors import InputError

#: Gaussian SSIM window (Wang et al. 2004): sigma 1.5, truncated to 11x11
SSIM_SIGMA: float = 1.5
#: half-width of that window (skimage: truncate 3.5 sigma -> 11 px), the border skimage skips
SSIM_PAD: int = 5


def _prepare(pred, gt, mask, data_range):
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if pred.shape != gt.shape:
        raise InputError(f"image shapes differ: rendered {pred.shape}, GT {gt.shape}")
    if data_range is None:
        data_range = 255.0 if gt.dtype == np.uint8 else 1.0
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != gt.shape[:2]:
            raise InputError(f"mask shape {mask.shape} does not match the image {gt.shape[:2]}")
        if not mask.any():
            raise InputError("mask selects no pixel")
    return pred.astype(np.float64), gt.astype(np.float64), mask, float(data_range)


def psnr(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
         data_range: float | None = None) -> float:
    """PSNR (dB) of (H, W[, C]) ``pred`` against ``gt``, over the (H, W) ``mask`` if given
    (inf for identical images)."""
    p, g, m, dr = _prepare(pred, gt, mask, data_range)
    if m is not None:
        p, g = p[m], g[m]
    if np.array_equal(p, g):
        return float("inf")
    return float(peak_signal_noise_ratio(g, p, data_range=dr))


def ssim(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
         data_range: float | None = None) -> float:
    """SSIM of (H, W[, C]) ``pred`` against ``gt`` (mean over the (H, W) ``mask`` if given)."""
    p, g, m, dr = _prepare(pred, gt, mask, data_range)
    channel_axis = -1 if g.ndim == 3 else None
    mssim, smap = structural_similarity(g, p, data_range=dr, channel_axis=channel_axis,
                                        gaussian_weights=True, sigma=SSIM_SIGMA,
                                        use_sample_covariance=False, full=True)
    if m is None:
        return float(mssim)
    if smap.ndim == 3:
        smap = smap.mean(axis=-1)  # (H, W)
    # skimage's mean leaves out a border of half a window, where the filter is padded; do the
    # same inside the mask so that an all-True mask gives skimage's value
    inner = np.zeros_like(m)
    inner[SSIM_PAD:-SSIM_PAD, SSIM_PAD:-SSIM_PAD] = True
    sel = m & inner
    if not sel.any():
        raise InputError(f"mask selects no pixel farther than {SSIM_PAD} px from the border")
    return float(smap[sel].mean())
