"""TSDF fusion of depth maps and marching cubes (scikit-image): a mesh of the static scene.

The SLAM fuses the map's rendered depth at its keyframes; anything else that has depth maps,
poses and intrinsics can call :func:`tsdf_fusion` too. Host-side: the volume is a plain numpy
array, fused by the native C kernel (OpenMP) or by the numpy loop that is its reference, and
scikit-image's marching cubes runs on the CPU.
"""

from __future__ import annotations

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from rosejax.errors import InputError
from rosejax.geometry.warp import backproject

#: truncation distance in voxels when none is given (KinectFusion-style, a few voxels)
DEFAULT_TRUNCATION_VOXELS: float = 4.0
#: the volume's bounds extend this many truncation distances beyond the observed points
BOUNDS_MARGIN: float = 1.5
#: refuse volumes larger than this many voxels (about 1.2 GB of float32 state)
MAX_VOXELS: int = 100_000_000
#: voxels the numpy reference fuses at a time (each through every frame): bounds the per-frame temporaries (~60 bytes
#: a voxel) without changing the result. On teddy's 39 keyframes: 2^21 / 2^19 / 2^18 -> peak
#: 388 / 240 / 225 MiB, 23.9 / 20.3 / 19.1 s (the smaller chunks stay in cache), the same mesh
CHUNK_VOXELS: int = 1 << 18


def _native_fuse():
    """The C kernel rj_tsdf_fuse (rosejax/raster/_native/raster.c) as a ctypes function, or None
    when the native library is not built, is turned off, or predates it."""
    from rosejax.raster import native

    if not native.available():
        return None
    return getattr(native._LIB, "rj_tsdf_fuse", None)  # its ctypes signature: native._load


def _backproject(depth, K, c2w, stride=4):
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    z = depth[v, u]
    ok = np.isfinite(z) & (z > 0)
    u, v, z = u[ok], v[ok], z[ok]
    cam = np.asarray(backproject(np.stack([u, v], -1).astype(np.float32), z, K), np.float64)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def tsdf_fusion(
    depths: np.ndarray,  # (T, H, W) metres, 0 / NaN = no measurement
    c2w: np.ndarray,  # (T, 4, 4) camera-to-world
    K: np.ndarray,  # (3, 3)
    voxel_size: float,
    *,
    colors: np.ndarray | None = None,  # (T, H, W, 3) uint8 or float in [0, 1]
    valid: np.ndarray | None = None,  # (T, H, W) bool: pixels allowed to fuse (e.g. static)
    truncation: float | None = None,
    max_depth: float | None = None,
    chunk_voxels: int = CHUNK_VOXELS,
    native: bool | None = None,
) -> trimesh.Trimesh:
    """Fuse depth maps into a truncated signed distance volume and extract its zero level set.

    native: fuse with the C kernel (OpenMP over voxels; None: when it is built and not turned
    off by ROSEJAX_NATIVE=0) or with the numpy loop below, its reference (chunked: bounded
    temporaries). They give the same volume, bit for bit (tests/backend/test_mesh.py).
    """
    depths = np.asarray(depths, np.float32)
    K = np.asarray(K, np.float64)  # the pixel of a voxel in double, in both paths
    if depths.ndim != 3 or len(depths) == 0:
        raise InputError(f"depths has shape {depths.shape}, expected (T, H, W) with T >= 1")
    if c2w.shape != (len(depths), 4, 4):
        raise InputError(f"c2w has shape {c2w.shape}, expected ({len(depths)}, 4, 4)")
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise InputError(f"voxel_size = {voxel_size}, expected a positive size in metres")
    trunc = float(truncation or DEFAULT_TRUNCATION_VOXELS * voxel_size)
    dep = np.where(np.isfinite(depths), depths, 0.0)
    if max_depth is not None:
        dep = np.where(dep <= max_depth, dep, 0.0)
    if valid is not None:
        dep = np.where(valid, dep, 0.0)
    pts = np.concatenate([_backproject(d, K, p) for d, p in zip(dep, c2w)])
    if len(pts) == 0:
        raise InputError("tsdf_fusion: no valid depth in any frame")
    lo = pts.min(0) - BOUNDS_MARGIN * trunc
    hi = pts.max(0) + BOUNDS_MARGIN * trunc
    dims = np.ceil((hi - lo) / voxel_size).astype(int) + 1
    if np.prod(dims) > MAX_VOXELS:
        raise InputError(f"volume of {dims.tolist()} voxels at {voxel_size} m exceeds {MAX_VOXELS}; "
                         f"use a larger voxel_size")
    n_vox = int(np.prod(dims))
    tsdf = np.ones(n_vox, np.float32)
    weight = np.zeros(n_vox, np.float32)
    rgb = np.zeros((n_vox, 3), np.float32) if colors is not None else None
    h, w = dep.shape[1:]
    w2cs = [np.linalg.inv(p) for p in c2w]
    fuse = _native_fuse() if native is None or native else None
    if native and fuse is None:
        raise InputError("tsdf_fusion: native=True but the native kernel is not available")
    if fuse is not None:
        rt = np.stack([np.concatenate([m[:3, :3].astype(np.float32).ravel(), m[:3, 3].astype(np.float32)])
                       for m in w2cs])  # (T, 12) float32, as the reference casts them
        kk = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float64)
        col = None
        if colors is not None:  # the reference's per-sample conversion, done once
            col = np.ascontiguousarray(colors, np.float32) / np.float32(255.0) if colors.dtype == np.uint8 \
                else np.ascontiguousarray(colors, np.float32)
        dep32 = np.ascontiguousarray(dep, np.float32)
        lo64 = np.ascontiguousarray(lo, np.float64)
        fuse(dep32.ctypes.data, len(dep32), h, w, rt.ctypes.data, kk.ctypes.data,
             None if col is None else col.ctypes.data, int(dims[0]), int(dims[1]), int(dims[2]),
             lo64.ctypes.data, float(voxel_size), float(trunc), tsdf.ctypes.data, weight.ctypes.data,
             None if rgb is None else rgb.ctypes.data)
    else:
        # the voxels in chunks, each through every frame in order (a voxel's running average sees
        # the frames in the same order as a whole-volume pass): the per-frame temporaries are a
        # chunk's, not the volume's (a 30 M-voxel volume needed ~3 GB of them)
        for start in range(0, n_vox, chunk_voxels):
            sl = slice(start, min(start + chunk_voxels, n_vox))
            ijk = np.stack(np.unravel_index(np.arange(sl.start, sl.stop), dims), -1).astype(np.float32)
            centres = (ijk * voxel_size + lo).astype(np.float32).T.copy()  # voxel centres, world frame (3, C)
            c_tsdf, c_weight = tsdf[sl], weight[sl]  # views: updated in place
            c_rgb = rgb[sl] if rgb is not None else None
            for t in range(len(dep)):
                w2c = w2cs[t]
                # R x + t as three float32 products summed in order (not a BLAS matmul, whose
                # order and FMA use vary): the C kernel does the same, to the last bit
                R, tr = w2c[:3, :3].astype(np.float32), w2c[:3, 3].astype(np.float32)
                cam = [((centres[0] * R[a, 0] + centres[1] * R[a, 1]) + centres[2] * R[a, 2]) + tr[a]
                       for a in range(3)]
                z = cam[2]
                front = z > 1e-6
                zs = np.where(front, z, 1.0)
                u = np.rint(K[0, 0] * cam[0] / zs + K[0, 2]).astype(np.int64)
                v = np.rint(K[1, 1] * cam[1] / zs + K[1, 2]).astype(np.int64)
                inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
                idx = np.nonzero(inside)[0]
                d = dep[t][v[idx], u[idx]]
                sdf = d - z[idx]
                use = (d > 0) & (sdf > -trunc)  # behind the surface by more than trunc: unknown
                idx, sdf = idx[use], sdf[use]
                val = np.minimum(1.0, sdf / trunc)
                wt = c_weight[idx]
                c_tsdf[idx] = (c_tsdf[idx] * wt + val) / (wt + 1)
                if c_rgb is not None:  # only the pixels the chunk samples, not the whole image per chunk
                    c = np.asarray(colors[t][v[idx], u[idx]], np.float32)
                    c = c / 255.0 if colors.dtype == np.uint8 else c
                    c_rgb[idx] = (c_rgb[idx] * wt[:, None] + c) / (wt[:, None] + 1)
                c_weight[idx] = wt + 1
    vol = tsdf.reshape(dims)
    observed = weight.reshape(dims) > 0
    if not observed.any() or vol[observed].min() > 0 or vol[observed].max() < 0:
        raise InputError("tsdf_fusion: the volume has no zero crossing (no surface observed)")
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(voxel_size,) * 3, mask=observed)
    verts = verts + lo
    vcol = None
    if rgb is not None:
        near = np.clip(np.rint((verts - lo) / voxel_size).astype(int), 0, dims - 1)
        flat = np.ravel_multi_index(near.T, dims)
        vcol = (np.clip(rgb[flat], 0, 1) * 255 + 0.5).astype(np.uint8)
    return trimesh.Trimesh(vertices=verts, faces=faces, vertex_colors=vcol, process=False)
