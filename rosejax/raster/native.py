"""Native (C, OpenMP) CPU rendering: the whole render in one call each way, and the
compositing and the binning on their own (the same functions as ``rasterize.composite`` and
``rasterize.bin_gaussians``).

``render_native`` is what ``render_with_capacity`` runs on the CPU: projection and EWA
footprint (as ``project.project`` / ``footprint_extent``, in double precision), binning and
compositing in one C call, and their backward (the compositing's, then the projection's chain
rule: Gaussian fields, pose, intrinsics) in one more, behind one ``jax.custom_vjp``. The
forward hands its bins and projection to the backward (no re-binning, no re-projection).
``count_native`` is ``required_capacity`` by the same projection (so a capacity sized by it
always fits). These calls are XLA FFI custom calls (``jax.ffi``: XLA's buffers in and out, no
host callback) when this jax has them, else ``jax.pure_callback``; the same C code either way.

``composite_native`` has the signature and the outputs of ``rasterize.composite`` and is a
``jax.custom_vjp`` whose forward and backward run the C kernels of ``_native/raster.c``
through ``jax.pure_callback`` (so it works under jit, grad, vmap and scan, on the CPU only).
``composite_auto`` picks it on the CPU when the library is built and the pure-JAX
``rasterize.composite`` everywhere else (``jax.lax.platform_dependent``).

``bin_native`` gives exactly the lists of ``rasterize.bin_gaussians`` (numpy / XLA: the slow
references) with a C radix sort of the depths and a counting sort by tile; ``bin_auto`` picks
it on the CPU when the library is built.

The library is the optional extension module ``rosejax.raster._rasterc`` built by setup.py;
``available()`` says whether it was built and loads, ``info()`` what it runs. Environment (read
once): ``ROSEJAX_NATIVE=0`` turns it off (the pure-JAX path everywhere);
``ROSEJAX_NATIVE_FFI=0`` keeps the host callbacks; ``ROSEJAX_NATIVE_ISA=base|avx2`` caps the
kernels (default: the best of baseline / AVX2+FMA / AVX-512 the CPU has); OpenMP threads over
tiles, ``OMP_NUM_THREADS`` as usual. Results are deterministic and independent of the thread
count.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.util
import os

import jax
import jax.numpy as jnp
import numpy as np

from rosejax.core.constants import ALPHA_MAX, ALPHA_MIN, DILATION_2D, NEAR_PLANE, TILE_SIZE, TRANSMITTANCE_MIN
from rosejax.raster.rasterize import TileBins, bin_gaussians, bin_gaussians_xla, composite, tile_grid, tile_ranges

__all__ = ["available", "bin_auto", "bin_native", "composite_auto", "composite_native", "count_native", "info",
           "render_native", "render_native_applies", "set_isa"]

_MODULE = "rosejax.raster._rasterc"
_ABI_VERSION = 3
_ENABLED = os.environ.get("ROSEJAX_NATIVE", "1").strip().lower() not in ("0", "false", "no", "off")

_LIB: ctypes.CDLL | None = None
_WHY_NOT: str | None = None

# the thresholds as the float32 numbers the JAX path compares against
_AMAX, _AMIN, _TMIN = (float(np.float32(x)) for x in (ALPHA_MAX, ALPHA_MIN, TRANSMITTANCE_MIN))
_NEAR, _DIL = float(np.float32(NEAR_PLANE)), float(np.float32(DILATION_2D))


def _load() -> None:
    global _LIB, _WHY_NOT
    if not _ENABLED:
        _WHY_NOT = "disabled by ROSEJAX_NATIVE=0"
        return
    try:
        spec = importlib.util.find_spec(_MODULE)
    except (ImportError, ValueError) as err:
        spec, _WHY_NOT = None, f"{_MODULE}: {err}"
    if spec is None or not spec.origin or not os.path.isfile(spec.origin):
        _WHY_NOT = _WHY_NOT or f"{_MODULE} is not built (pip install -e . compiles it; see setup.py)"
        return
    try:
        lib = ctypes.CDLL(spec.origin)
    except OSError as err:
        _WHY_NOT = f"cannot load {spec.origin}: {err}"
        return
    if lib.rj_abi_version() != _ABI_VERSION:
        _WHY_NOT = f"{spec.origin} has ABI {lib.rj_abi_version()}, expected {_ABI_VERSION}: rebuild it"
        return
    if lib.rj_tile_size() != TILE_SIZE:
        _WHY_NOT = f"the library is built for {lib.rj_tile_size()}-pixel tiles, TILE_SIZE is {TILE_SIZE}"
        return
    p, i64, i32, f32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int32, ctypes.c_float
    common = [p, p, p, p, p, i64, p, p, i64, i64, i32, i32, i32, f32, f32, f32]
    lib.rj_composite_fwd.argtypes = common + [p, p]
    lib.rj_composite_fwd.restype = ctypes.c_int
    lib.rj_composite_bwd.argtypes = common + [p] * 8
    lib.rj_composite_bwd.restype = ctypes.c_int
    lib.rj_bin.argtypes = [p, p, p, p, p, i64, i32, i64, i64, i32, p, p, p, p]
    lib.rj_bin.restype = ctypes.c_int
    # the whole render: gaussians (6 arrays), n, d, w2c, intrinsics, width, height, capacity, near, dilation,
    # the three thresholds
    scene = [p] * 6 + [i64, i32, p, p, i32, i32, i64, f32, f32, f32, f32, f32]
    # outputs: color, depth, features, T_final, ids, tile_start, tile_count, total; the projection (or NULL)
    lib.rj_render_fwd.argtypes = scene + [p] * 8 + [p] * 2
    lib.rj_render_fwd.restype = ctypes.c_int
    # inputs: the bins, the outputs and their cotangents, the projection (or NULL); outputs: the gradients
    lib.rj_render_bwd.argtypes = scene + [p] * 3 + [p] * 8 + [p] * 2 + [p] * 8
    lib.rj_render_bwd.restype = ctypes.c_int
    lib.rj_render_count.argtypes = [p] * 4 + [i64, p, p, i32, i32, f32, f32, f32, p]
    lib.rj_render_count.restype = ctypes.c_int
    lib.rj_has_ffi.restype = ctypes.c_int
    lib.rj_isa.restype = ctypes.c_char_p
    lib.rj_set_isa.argtypes = [ctypes.c_int]
    lib.rj_set_num_threads.argtypes = [ctypes.c_int]
    lib.rj_set_num_threads.restype = None
    if hasattr(lib, "rj_tsdf_fuse"):  # rosejax.backend.mesh's fusion kernel
        lib.rj_tsdf_fuse.argtypes = [p, i64, i64, i64, p, p, p, i64, i64, i64, p, f32, f32, p, p, p]
        lib.rj_tsdf_fuse.restype = ctypes.c_int
    _LIB = lib


_load()

# The fused render runs as XLA FFI custom calls (no host callback: XLA's own buffers in and out)
# when this jax has jax.ffi and the library has the handlers; ROSEJAX_NATIVE_FFI=0 keeps the
# jax.pure_callback route (same C code, same results), as does any failure to register.
_FFI_TARGETS = {"fwd": "rosejax_render_fwd", "bwd": "rosejax_render_bwd", "count": "rosejax_render_count"}
_FFI = False
_FFI_WHY_NOT: str | None = None


def _register_ffi() -> None:
    global _FFI, _FFI_WHY_NOT
    if _LIB is None:
        _FFI_WHY_NOT = _WHY_NOT
        return
    if os.environ.get("ROSEJAX_NATIVE_FFI", "1").strip().lower() in ("0", "false", "no", "off"):
        _FFI_WHY_NOT = "disabled by ROSEJAX_NATIVE_FFI=0"
        return
    try:
        import jax.ffi as jffi

        if not _LIB.rj_has_ffi():
            raise RuntimeError("the library was built without the FFI handlers")
        for kind, target in _FFI_TARGETS.items():
            jffi.register_ffi_target(target, jffi.pycapsule(getattr(_LIB, f"rj_ffi_render_{kind}")), platform="cpu")
        _FFI = True
    except Exception as err:  # noqa: BLE001 - an older jax, or a registration it refuses: host callbacks
        _FFI_WHY_NOT = f"{type(err).__name__}: {err}"


_register_ffi()


def available() -> bool:
    """True when the native kernel is built, loads, and is not turned off by ROSEJAX_NATIVE=0."""
    return _LIB is not None


_ISAS = ("base", "avx2", "avx512")


def info() -> dict:
    """What the library is: its path, the OpenMP threads (0: built without OpenMP), the kernels
    in use ("base", "avx2" or "avx512": the best the CPU supports, or ROSEJAX_NATIVE_ISA)."""
    if _LIB is None:
        return {"available": False, "reason": _WHY_NOT}
    return {"available": True, "path": _LIB._name, "openmp_threads": _LIB.rj_max_threads(),
            "isa": _LIB.rj_isa().decode(), "isas_supported": list(_ISAS[: _LIB.rj_isa_supported() + 1]),
            "ffi": _FFI, **({} if _FFI else {"ffi_reason": _FFI_WHY_NOT})}


def uses_ffi() -> bool:
    """True when the fused render runs as XLA FFI custom calls (else through jax.pure_callback)."""
    return _FFI


def set_isa(isa: str) -> str:
    """Use the "base", "avx2" or "avx512" kernels from now on (at most what the CPU supports;
    for tests and benchmarks). Returns the kernels now in use."""
    if _LIB is None:
        raise RuntimeError(f"the native compositing kernel is not available: {_WHY_NOT}")
    return _ISAS[_LIB.rj_set_isa(_ISAS.index(isa))]


def set_threads(n: int) -> None:
    """OpenMP threads of the native calls made from the calling thread (tests only: the
    callbacks of jitted code run on XLA's threads, which OMP_NUM_THREADS governs)."""
    _LIB.rj_set_num_threads(int(n))


# ----------------------------------------------------------------------------------------------
# host side

def _f32(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float32)


def _i32(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.int32)


def _scene_args(means2d, conics, opac, values, ids, start, count, width, height):
    arrs = (_f32(means2d), _f32(conics), _f32(opac), _f32(values), _i32(ids), _i32(start), _i32(count))
    m, c, o, v, i, s, k = arrs
    n, ch = v.shape
    ptr = lambda a: a.ctypes.data  # noqa: E731
    args = (ptr(m), ptr(c), ptr(o), ptr(v), ptr(i), i.shape[0], ptr(s), ptr(k), s.shape[0], n, ch,
            width, height, _AMAX, _AMIN, _TMIN)
    return args, arrs  # keep the arrays alive while the pointers are in use


def _check(rc: int, what: str) -> None:
    if rc:
        reason = {1: "bad sizes", 2: "tile_start / tile_count do not match the image's tile grid",
                  3: "out of memory", 4: "a tile box lies outside the tile grid"}.get(rc, f"error {rc}")
        raise RuntimeError(f"native {what}: {reason}")


def fwd_host(means2d, conics, opac, values, ids, start, count, *, width, height):
    args, keep = _scene_args(means2d, conics, opac, values, ids, start, count, width, height)
    ch = keep[3].shape[1]
    acc = np.empty((height, width, ch), np.float32)
    t_final = np.empty((height, width), np.float32)
    _check(_LIB.rj_composite_fwd(*args, acc.ctypes.data, t_final.ctypes.data), "composite forward")
    return acc, t_final


def bwd_host(means2d, conics, opac, values, ids, start, count, acc, t_final, g_acc, g_t, *, width, height):
    args, keep = _scene_args(means2d, conics, opac, values, ids, start, count, width, height)
    n, ch = keep[3].shape
    extra = (_f32(acc), _f32(t_final), _f32(g_acc), _f32(g_t))
    out = (np.empty((n, 2), np.float32), np.empty((n, 3), np.float32), np.empty((n,), np.float32),
           np.empty((n, ch), np.float32))
    _check(_LIB.rj_composite_bwd(*args, *(a.ctypes.data for a in extra), *(a.ctypes.data for a in out)),
           "composite backward")
    return out


def bin_host(x0, y0, w, h, depths, *, ntx, n_tiles, capacity, threads=0):
    x0, y0, w, h, depths = _i32(x0), _i32(y0), _i32(w), _i32(h), _f32(depths)
    ids = np.empty(capacity, np.int32)
    start = np.empty(n_tiles, np.int32)
    count = np.empty(n_tiles, np.int32)
    total = np.zeros(1, np.int32)
    _check(_LIB.rj_bin(x0.ctypes.data, y0.ctypes.data, w.ctypes.data, h.ctypes.data, depths.ctypes.data,
                       depths.shape[0], ntx, n_tiles, capacity, threads, ids.ctypes.data, start.ctypes.data,
                       count.ctypes.data, total.ctypes.data), "binning")
    return ids, start, count, total[0]


# ----------------------------------------------------------------------------------------------
# JAX side

def bin_native(means2d, depths, extent, visible, width: int, height: int, capacity: int) -> TileBins:
    """``rasterize.bin_gaussians`` computed by the C binning (CPU only): identical lists, slots
    and counts (a radix sort of the depths and a counting sort by tile, in one host callback)."""
    if _LIB is None:
        raise RuntimeError(f"the native kernels are not available: {_WHY_NOT}")
    if jnp.result_type(depths) != jnp.float32:
        raise TypeError(f"bin_native sorts float32 depths, got {jnp.result_type(depths)} (bin_auto handles that)")
    ntx, nty = tile_grid(width, height)
    n_tiles = ntx * nty
    x0, y0, w, h = tile_ranges(means2d, extent, visible, width, height)
    shapes = (jax.ShapeDtypeStruct((capacity,), jnp.int32), jax.ShapeDtypeStruct((n_tiles,), jnp.int32),
              jax.ShapeDtypeStruct((n_tiles,), jnp.int32), jax.ShapeDtypeStruct((), jnp.int32))
    fn = functools.partial(bin_host, ntx=ntx, n_tiles=n_tiles, capacity=capacity)
    ids, start, count, total = jax.pure_callback(
        fn, shapes, x0, y0, w, h, jax.lax.stop_gradient(depths), vmap_method="sequential")
    return TileBins(ids, start, count, total)


def bin_auto(means2d, depths, extent, visible, width: int, height: int, capacity: int) -> TileBins:
    """The C binning on the CPU when the library is available, ``rasterize.bin_gaussians``
    (numpy on the CPU, XLA elsewhere) otherwise."""
    if _LIB is None or means2d.shape[0] == 0 or jnp.result_type(depths) != jnp.float32:
        # (float64 depths under x64: the kernel sorts float32 keys, which could merge distinct depths)
        return bin_gaussians(means2d, depths, extent, visible, width, height, capacity)
    return jax.lax.platform_dependent(
        means2d, depths, extent, visible,
        cpu=lambda *a: bin_native(*a, width, height, capacity),
        default=lambda *a: bin_gaussians_xla(*a, width, height, capacity),
    )


def _fwd_call(means2d, conics, opac, values, bins: TileBins, width: int, height: int):
    ch = values.shape[1]
    shapes = (jax.ShapeDtypeStruct((height, width, ch), jnp.float32),
              jax.ShapeDtypeStruct((height, width), jnp.float32))
    fn = functools.partial(fwd_host, width=width, height=height)
    return jax.pure_callback(fn, shapes, means2d, conics, opac, values, bins.gaussian_ids, bins.tile_start,
                             bins.tile_count, vmap_method="sequential")


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _composite(means2d, conics, opac, values, bins: TileBins, width: int, height: int):
    return _fwd_call(means2d, conics, opac, values, bins, width, height)


def _composite_fwd(means2d, conics, opac, values, bins, width, height):
    acc, t_final = _fwd_call(means2d, conics, opac, values, bins, width, height)
    return (acc, t_final), (means2d, conics, opac, values, bins, acc, t_final)


def _composite_bwd(width, height, res, cts):
    means2d, conics, opac, values, bins, acc, t_final = res
    g_acc, g_t = cts
    n, ch = values.shape
    shapes = (jax.ShapeDtypeStruct((n, 2), jnp.float32), jax.ShapeDtypeStruct((n, 3), jnp.float32),
              jax.ShapeDtypeStruct((n,), jnp.float32), jax.ShapeDtypeStruct((n, ch), jnp.float32))
    fn = functools.partial(bwd_host, width=width, height=height)
    gm, gc, go, gv = jax.pure_callback(
        fn, shapes, means2d, conics, opac, values, bins.gaussian_ids, bins.tile_start, bins.tile_count,
        acc, t_final, jnp.asarray(g_acc, jnp.float32), jnp.asarray(g_t, jnp.float32), vmap_method="sequential")
    return gm, gc, go, gv, None  # the integer bins get no cotangent


_composite.defvjp(_composite_fwd, _composite_bwd)


def composite_native(means2d, conics, opac, values, bins: TileBins, width: int, height: int):
    """``rasterize.composite`` computed by the native kernel (CPU only; float32).

    Returns the accumulated values (H, W, Ch) = sum_i w_i v_i and the final transmittance (H, W).
    """
    if _LIB is None:
        raise RuntimeError(f"the native compositing kernel is not available: {_WHY_NOT}")
    ntx, nty = tile_grid(width, height)
    if bins.tile_start.shape != (ntx * nty,) or bins.tile_count.shape != (ntx * nty,):
        raise ValueError(f"bins have {bins.tile_start.shape[0]} tiles, a {width}x{height} image has {ntx * nty}")
    n, ch = values.shape
    dtype = jnp.result_type(means2d, conics, opac, values)  # float64 under x64: cast back at the end
    if n == 0:
        return jnp.zeros((height, width, ch), dtype), jnp.ones((height, width), dtype)
    if ch == 0:  # nothing to accumulate: the kernel wants at least one channel
        return composite(means2d, conics, opac, values, bins, width, height)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    bins = TileBins(i32(bins.gaussian_ids), i32(bins.tile_start), i32(bins.tile_count), i32(bins.n_intersections))
    acc, t_final = _composite(f32(means2d), f32(conics), f32(opac), f32(values), bins, width, height)
    return acc.astype(dtype), t_final.astype(dtype)


def composite_auto(means2d, conics, opac, values, bins: TileBins, width: int, height: int):
    """The native kernel on the CPU when it is available, ``rasterize.composite`` elsewhere."""
    if values.shape[0] == 0:  # (rasterize.composite cannot gather from empty arrays)
        dtype = jnp.result_type(means2d, conics, opac, values)
        return jnp.zeros((height, width, values.shape[1]), dtype), jnp.ones((height, width), dtype)
    if _LIB is None or values.shape[1] == 0:
        return composite(means2d, conics, opac, values, bins, width, height)
    return jax.lax.platform_dependent(
        means2d, conics, opac, values, bins,
        cpu=lambda *a: composite_native(*a, width, height),
        default=lambda *a: composite(*a, width, height),
    )


# ----------------------------------------------------------------------------------------------
# the whole render in C: projection, footprint, binning and compositing, and their backward

_FIELDS = ("means", "log_scales", "quats", "opacity_logits", "colors", "features")


def _render_scene_args(arrays, w2c, intr, width, height, capacity):
    means, log_scales, quats, logits, colors, features = (_f32(a) for a in arrays)
    w2c, intr = _f32(w2c), _f32(intr)
    n, d = features.shape
    keep = (means, log_scales, quats, logits, colors, features, w2c, intr)
    ptrs = tuple(a.ctypes.data for a in keep[:6])
    args = ptrs + (n, d, w2c.ctypes.data, intr.ctypes.data, width, height, capacity, _NEAR, _DIL, _AMAX, _AMIN, _TMIN)
    return args, keep


_REC = 8  # floats per Gaussian in the projection the forward hands to the backward (raster.c: GP)


def render_fwd_host(means, log_scales, quats, logits, colors, features, w2c, intr, *, width, height, capacity,
                    residuals):
    args, keep = _render_scene_args((means, log_scales, quats, logits, colors, features), w2c, intr, width, height,
                                    capacity)
    n, d = keep[5].shape
    n_tiles = int(np.prod(tile_grid(width, height)))
    outs = (np.empty((height, width, 3), np.float32), np.empty((height, width), np.float32),
            np.empty((height, width, d), np.float32), np.empty((height, width), np.float32),
            np.empty(capacity, np.int32), np.empty(n_tiles, np.int32), np.empty(n_tiles, np.int32),
            np.zeros(1, np.int32))
    proj = (np.empty((n, _REC), np.float32), np.empty(n, np.float32)) if residuals else ()
    _check(_LIB.rj_render_fwd(*args, *(o.ctypes.data for o in outs), *((a.ctypes.data for a in proj) if residuals
                                                                        else (None, None))), "render forward")
    return outs[:7] + (outs[7][0],) + proj


def render_bwd_host(means, log_scales, quats, logits, colors, features, w2c, intr, ids, start, count, color, depth,
                    feat, t_final, g_color, g_depth, g_feat, g_t, rec, depths, *, width, height, capacity):
    args, keep = _render_scene_args((means, log_scales, quats, logits, colors, features), w2c, intr, width, height,
                                    capacity)
    bins = (_i32(ids), _i32(start), _i32(count))
    imgs = tuple(_f32(x) for x in (color, depth, feat, t_final, g_color, g_depth, g_feat, g_t))
    proj = (_f32(rec), _f32(depths)) if rec is not None else ()  # None: the backward projects again
    outs = tuple(np.empty(a.shape, np.float32) for a in keep)
    _check(_LIB.rj_render_bwd(*args, *(a.ctypes.data for a in bins + imgs), *((a.ctypes.data for a in proj) if proj
                                                                            else (None, None)),
                              *(a.ctypes.data for a in outs)), "render backward")
    return outs


def count_host(means, log_scales, quats, logits, w2c, intr, *, width, height):
    means, log_scales, quats, logits, w2c, intr = (_f32(a) for a in (means, log_scales, quats, logits, w2c, intr))
    total = np.zeros(1, np.int32)
    _check(_LIB.rj_render_count(means.ctypes.data, log_scales.ctypes.data, quats.ctypes.data, logits.ctypes.data,
                                means.shape[0], w2c.ctypes.data, intr.ctypes.data, width, height, _NEAR, _DIL, _AMIN,
                                total.ctypes.data), "intersection count")
    return total[0]


def render_native_applies(gaussians, world_to_camera, camera) -> bool:
    """Whether ``render_native`` takes this call: the library is available, the map is not
    empty, and every input is float32 (under x64, float64 inputs keep the JAX projection)."""
    if _LIB is None or gaussians.means.shape[0] == 0:
        return False
    leaves = [getattr(gaussians, f) for f in _FIELDS] + [world_to_camera, camera.fx, camera.fy, camera.cx, camera.cy]
    return all(jnp.result_type(x) == jnp.float32 for x in leaves)


def _intrinsics(camera):
    return jnp.stack([jnp.asarray(x, jnp.float32).reshape(()) for x in (camera.fx, camera.fy, camera.cx, camera.cy)])


def _render_fwd_call(arrays, w2c, intr, width, height, capacity, residuals=False):
    n, d = arrays[5].shape
    n_tiles = int(np.prod(tile_grid(width, height)))
    f32, i32 = jnp.float32, jnp.int32
    shapes = (jax.ShapeDtypeStruct((height, width, 3), f32), jax.ShapeDtypeStruct((height, width), f32),
              jax.ShapeDtypeStruct((height, width, d), f32), jax.ShapeDtypeStruct((height, width), f32),
              jax.ShapeDtypeStruct((capacity,), i32), jax.ShapeDtypeStruct((n_tiles,), i32),
              jax.ShapeDtypeStruct((n_tiles,), i32), jax.ShapeDtypeStruct((), i32))
    if residuals:  # the projection, so that the backward does not run it again
        shapes += (jax.ShapeDtypeStruct((n, _REC), f32), jax.ShapeDtypeStruct((n,), f32))
    if _FFI:
        return jax.ffi.ffi_call(_FFI_TARGETS["fwd"], shapes, vmap_method="sequential")(
            *arrays, w2c, intr, *_ffi_consts(width, height, capacity))
    fn = functools.partial(render_fwd_host, width=width, height=height, capacity=capacity, residuals=residuals)
    return jax.pure_callback(fn, shapes, *arrays, w2c, intr, vmap_method="sequential")


def _ffi_consts(width, height, capacity):
    """The thresholds and sizes the FFI handlers take as operands (raster.c, rj_ffi_*)."""
    return (jnp.array([_NEAR, _DIL, _AMAX, _AMIN, _TMIN], jnp.float32),
            jnp.array([width, height, capacity], jnp.int32))


@functools.partial(jax.custom_vjp, nondiff_argnums=(8, 9, 10))
def _render(means, log_scales, quats, logits, colors, features, w2c, intr, width, height, capacity):
    out = _render_fwd_call((means, log_scales, quats, logits, colors, features), w2c, intr, width, height, capacity)
    return out[:4] + (out[7],)


def _render_vjp_fwd(means, log_scales, quats, logits, colors, features, w2c, intr, width, height, capacity):
    arrays = (means, log_scales, quats, logits, colors, features)
    color, depth, feat, t, ids, start, count, total, rec, depths = _render_fwd_call(
        arrays, w2c, intr, width, height, capacity, residuals=True)
    return (color, depth, feat, t, total), (arrays, w2c, intr, (ids, start, count), (color, depth, feat, t),
                                            (rec, depths))


def _render_vjp_bwd(width, height, capacity, res, cts):
    arrays, w2c, intr, bins, outs, proj = res
    g_color, g_depth, g_feat, g_t, _ = cts
    shapes = tuple(jax.ShapeDtypeStruct(a.shape, jnp.float32) for a in arrays + (w2c, intr))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    cts = (f32(g_color), f32(g_depth), f32(g_feat), f32(g_t))
    if _FFI:
        return jax.ffi.ffi_call(_FFI_TARGETS["bwd"], shapes, vmap_method="sequential")(
            *arrays, w2c, intr, *_ffi_consts(width, height, capacity), *bins, *outs, *cts, *proj)
    fn = functools.partial(render_bwd_host, width=width, height=height, capacity=capacity)
    return jax.pure_callback(fn, shapes, *arrays, w2c, intr, *bins, *outs, *cts, *proj, vmap_method="sequential")


_render.defvjp(_render_vjp_fwd, _render_vjp_bwd)


def render_native(gaussians, world_to_camera, camera, capacity: int):
    """The whole render in C (CPU only, float32): projection and footprint (as
    ``project.project`` / ``footprint_extent``), binning (as ``bin_native``) and compositing (as
    ``composite_native``) in one host call, and their backward (the compositing's and the
    projection's chain rule) in one more, behind one ``jax.custom_vjp``.

    Returns color (H, W, 3) without background, depth (H, W), features (H, W, d), the final
    transmittance (H, W) and the required capacity; differentiable with respect to every
    Gaussian field, the pose and the intrinsics (fx, fy, cx, cy).
    """
    if not render_native_applies(gaussians, world_to_camera, camera):
        raise ValueError("render_native needs the native library, a non-empty map and float32 inputs")
    arrays = tuple(getattr(gaussians, f) for f in _FIELDS)
    return _render(*arrays, world_to_camera, _intrinsics(camera), camera.width, camera.height, int(capacity))


def count_native(gaussians, world_to_camera, camera):
    """``required_capacity`` by the projection of ``render_native`` (CPU only): the same boxes."""
    if not render_native_applies(gaussians, world_to_camera, camera):
        raise ValueError("count_native needs the native library, a non-empty map and float32 inputs")
    g = jax.lax.stop_gradient((gaussians.means, gaussians.log_scales, gaussians.quats, gaussians.opacity_logits,
                               world_to_camera, _intrinsics(camera)))
    shape = jax.ShapeDtypeStruct((), jnp.int32)
    if _FFI:
        return jax.ffi.ffi_call(_FFI_TARGETS["count"], shape, vmap_method="sequential")(
            *g, *_ffi_consts(camera.width, camera.height, 0))
    fn = functools.partial(count_host, width=camera.width, height=camera.height)
    return jax.pure_callback(fn, shape, *g, vmap_method="sequential")
