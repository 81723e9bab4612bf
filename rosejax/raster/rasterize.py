"""Tile-based, exact alpha compositing with a custom VJP.

Pipeline (all jit-compatible, static shapes):
  1. ``bin_gaussians``: every visible Gaussian is listed in each 16x16 tile its opacity-aware
     footprint box touches; the list is sorted by (tile, depth) into a buffer of static
     ``capacity``. Overflow is reported, never hidden (see ``render``).
  2. ``composite``: all tiles walk their depth-sorted lists in lock step, CHUNK_SIZE Gaussians
     per step, until every tile has either exhausted its list or saturated (every pixel's
     transmittance below the floor). Nothing is truncated.
  3. The VJP re-walks the lists front to back with the saved final colour and transmittance:
     the "colour behind Gaussian i" that the 3DGS backward accumulates back to front is the
     final colour minus the prefix, so no per-pixel record of Gaussians is stored.

Within a chunk the transmittance prefix product is a cumulative sum of log(1 - alpha) done as a
matmul with a triangular matrix: on CPU that runs through the fast GEMM path instead of a
sequential scan.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from rosejax.core.constants import (ALPHA_MAX, ALPHA_MIN, CHUNK_SIZE, PARALLEL_STREAMS, TILE_GROUP, TILE_SIZE,
                               TRANSMITTANCE_MIN)


class TileBins(eqx.Module):
    """Depth-sorted per-tile Gaussian lists in one flat buffer."""

    gaussian_ids: Int[Array, " C"]  # sorted by (tile, depth); slots past the end hold 0
    tile_start: Int[Array, " T"]  # first slot of each tile's list
    tile_count: Int[Array, " T"]  # length of each tile's list
    n_intersections: Int[Array, ""]  # required capacity; > C means overflow


def tile_grid(width: int, height: int) -> tuple[int, int]:
    return -(-width // TILE_SIZE), -(-height // TILE_SIZE)


def tile_ranges(means2d, extent, visible, width: int, height: int):
    """Inclusive-exclusive tile index ranges [x0, x1) x [y0, y1) of each Gaussian's box."""
    ntx, nty = tile_grid(width, height)
    m = jax.lax.stop_gradient(means2d)
    lo = jnp.floor((m - extent) / TILE_SIZE)
    hi = jnp.floor((m + extent) / TILE_SIZE) + 1
    # clip in float first so that huge or non-finite boxes cannot overflow int32
    lo = jnp.nan_to_num(lo, nan=0.0)
    hi = jnp.nan_to_num(hi, nan=0.0)
    x0 = jnp.clip(lo[:, 0], 0, ntx).astype(jnp.int32)
    x1 = jnp.clip(hi[:, 0], 0, ntx).astype(jnp.int32)
    y0 = jnp.clip(lo[:, 1], 0, nty).astype(jnp.int32)
    y1 = jnp.clip(hi[:, 1], 0, nty).astype(jnp.int32)
    ok = visible & jnp.all(jnp.isfinite(m), -1)
    w = jnp.where(ok, jnp.maximum(x1 - x0, 0), 0)
    h = jnp.where(ok, jnp.maximum(y1 - y0, 0), 0)
    return x0, y0, w, h


def count_intersections(means2d, extent, visible, width: int, height: int) -> Int[Array, ""]:
    _, _, w, h = tile_ranges(means2d, extent, visible, width, height)
    return jnp.sum(w * h)


def bin_gaussians_xla(means2d, depths, extent, visible, width: int, height: int, capacity: int) -> TileBins:
    """Sorted (tile, depth) intersection lists in a buffer of ``capacity`` slots (XLA ops)."""
    ntx, nty = tile_grid(width, height)
    n_tiles = ntx * nty
    n = means2d.shape[0]
    if n == 0:
        z = jnp.zeros(n_tiles, jnp.int32)
        return TileBins(jnp.zeros(capacity, jnp.int32), z, z, jnp.int32(0))
    x0, y0, w, h = tile_ranges(means2d, extent, visible, width, height)
    # front to back: rank Gaussians by depth once; slots are laid out in rank order
    order = jnp.argsort(jax.lax.stop_gradient(depths), stable=True).astype(jnp.int32)
    cnt = (w * h)[order]
    ends = jnp.cumsum(cnt)
    total = ends[-1]
    slot = jnp.arange(capacity, dtype=jnp.int32)
    # rank owning each slot: mark each list's first slot, then a running max (a segmented fill)
    first = jnp.where(cnt > 0, ends - cnt, capacity)
    rank = jax.lax.cummax(jnp.zeros(capacity, jnp.int32).at[first].max(jnp.arange(n, dtype=jnp.int32), mode="drop"))
    gid = order[rank]
    local = slot - (ends[rank] - cnt[rank])
    tx = x0[gid] + local % jnp.maximum(w[gid], 1)
    ty = y0[gid] + local // jnp.maximum(w[gid], 1)
    tile = jnp.where(slot < total, ty * ntx + tx, n_tiles)
    if (n_tiles + 1) * n < 2**31:
        # one packed int32 key (tile, depth rank) sorts ~10x faster than a two-operand sort
        key = jax.lax.sort(tile * n + rank)
        tile_sorted, gid_sorted = key // n, order[key % n]
    else:
        tile_sorted, rank_sorted = jax.lax.sort((tile, rank), num_keys=2)
        gid_sorted = order[rank_sorted]
    bounds = jnp.searchsorted(tile_sorted, jnp.arange(n_tiles + 1, dtype=jnp.int32), method="scan_unrolled")
    return TileBins(
        gaussian_ids=jnp.where(tile_sorted < n_tiles, gid_sorted, 0).astype(jnp.int32),
        tile_start=bounds[:-1].astype(jnp.int32),
        tile_count=(bounds[1:] - bounds[:-1]).astype(jnp.int32),
        n_intersections=total.astype(jnp.int32),
    )


def bin_reference(x0, y0, w, h, depths, ntx: int, n_tiles: int, capacity: int):
    """The binning of ``bin_gaussians_xla`` in numpy: same slots, same order, same outputs."""
    n = len(depths)
    order = np.argsort(depths, kind="stable").astype(np.int64)
    cnt = (w.astype(np.int64) * h)[order]
    total = int(cnt.sum())
    used = min(total, capacity)
    rank = np.repeat(np.arange(n), cnt)[:used]
    local = np.arange(used) - (np.cumsum(cnt) - cnt)[rank]
    gid = order[rank]
    wg = np.maximum(w[gid], 1)
    tile = (y0[gid] + local // wg) * ntx + (x0[gid] + local % wg)
    key = np.sort(tile * n + rank, kind="quicksort")  # unique keys: no stability needed
    tile_sorted = key // n
    ids = np.zeros(capacity, np.int32)
    ids[:used] = order[key % n]
    bounds = np.searchsorted(tile_sorted, np.arange(n_tiles + 1))
    return (ids, bounds[:-1].astype(np.int32), np.diff(bounds).astype(np.int32),
            np.int32(min(total, 2**31 - 1)))


def bin_gaussians_host(means2d, depths, extent, visible, width: int, height: int, capacity: int) -> TileBins:
    """``bin_gaussians_xla`` through a host callback: numpy's sorts are ~10x faster than XLA's
    on the CPU, and binning has no gradient, so leaving the traced graph here costs nothing."""
    ntx, nty = tile_grid(width, height)
    n_tiles = ntx * nty
    x0, y0, w, h = tile_ranges(means2d, extent, visible, width, height)
    shapes = (jax.ShapeDtypeStruct((capacity,), jnp.int32), jax.ShapeDtypeStruct((n_tiles,), jnp.int32),
              jax.ShapeDtypeStruct((n_tiles,), jnp.int32), jax.ShapeDtypeStruct((), jnp.int32))
    fn = lambda *a: bin_reference(*(np.asarray(x) for x in a), ntx, n_tiles, capacity)  # noqa: E731
    ids, start, count, total = jax.pure_callback(
        fn, shapes, x0, y0, w, h, jax.lax.stop_gradient(depths), vmap_method="sequential")
    return TileBins(ids, start, count, total)


def bin_gaussians(means2d, depths, extent, visible, width: int, height: int, capacity: int) -> TileBins:
    """Sorted (tile, depth) intersection lists: numpy on the CPU, XLA ops elsewhere."""
    if means2d.shape[0] == 0:
        return bin_gaussians_xla(means2d, depths, extent, visible, width, height, capacity)
    args = (means2d, depths, extent, visible)
    return jax.lax.platform_dependent(
        *args,
        cpu=lambda *a: bin_gaussians_host(*a, width, height, capacity),
        default=lambda *a: bin_gaussians_xla(*a, width, height, capacity),
    )


# ----------------------------------------------------------------------------------------------
# compositing

def _pixel_coords(tile_ids: Int[Array, " G"], width: int, height: int):
    """Pixel centres (G, P, 2) of the given tiles and a (G, P) in-image mask."""
    ntx, nty = tile_grid(width, height)
    j = jnp.arange(TILE_SIZE * TILE_SIZE) % TILE_SIZE
    i = jnp.arange(TILE_SIZE * TILE_SIZE) // TILE_SIZE
    tx = tile_ids % ntx
    ty = tile_ids // ntx
    u = tx[:, None] * TILE_SIZE + j[None, :]
    v = ty[:, None] * TILE_SIZE + i[None, :]
    inside = (u < width) & (v < height) & (tile_ids < ntx * nty)[:, None]
    return jnp.stack([u, v], -1).astype(jnp.float32), inside


def _tile_groups(bins: TileBins) -> Int[Array, "Q G"]:
    """Tiles in groups of TILE_GROUP, longest lists first, padded with the empty tile id n_tiles.

    Each group runs its own loop, so a group stops at its own longest list (load balance), and
    the per-group working set (G x P x B floats) stays in cache.
    """
    n_tiles = bins.tile_count.shape[0]
    n_groups = -(-n_tiles // TILE_GROUP)
    order = jnp.argsort(-bins.tile_count, stable=True).astype(jnp.int32)
    pad = jnp.full(n_groups * TILE_GROUP - n_tiles, n_tiles, jnp.int32)
    return jnp.concatenate([order, pad]).reshape(n_groups, TILE_GROUP)


def _streams(groups: Int[Array, "Q G"]) -> list[Int[Array, "q G"]]:
    """Split the groups into PARALLEL_STREAMS interleaved sets of similar total work."""
    k = min(PARALLEL_STREAMS, groups.shape[0])
    return [groups[i::k] for i in range(k)]


def _padded(bins: TileBins) -> TileBins:
    """The bins with one extra, empty tile at index n_tiles (the padding of the last group)."""
    z = jnp.zeros(1, jnp.int32)
    return TileBins(bins.gaussian_ids, jnp.concatenate([bins.tile_start, z]),
                    jnp.concatenate([bins.tile_count, z]), bins.n_intersections)


def tiles_to_image(x: Float[Array, "T P ..."], width: int, height: int) -> Float[Array, "H W ..."]:
    ntx, nty = tile_grid(width, height)
    rest = x.shape[2:]
    x = x.reshape((nty, ntx, TILE_SIZE, TILE_SIZE) + rest)
    x = jnp.moveaxis(x, 2, 1).reshape((nty * TILE_SIZE, ntx * TILE_SIZE) + rest)
    return x[:height, :width]


def image_to_tiles(x: Float[Array, "H W ..."], width: int, height: int) -> Float[Array, "T P ..."]:
    ntx, nty = tile_grid(width, height)
    rest = x.shape[2:]
    pad = [(0, nty * TILE_SIZE - height), (0, ntx * TILE_SIZE - width)] + [(0, 0)] * len(rest)
    x = jnp.pad(x, pad)
    x = x.reshape((nty, TILE_SIZE, ntx, TILE_SIZE) + rest)
    return jnp.moveaxis(x, 2, 1).reshape((nty * ntx, TILE_SIZE * TILE_SIZE) + rest)


def _inclusive_cumsum_matrix(b: int) -> Float[Array, "B B"]:
    # x @ M gives the inclusive prefix sum along the last axis
    return jnp.triu(jnp.ones((b, b), jnp.float32))


def _chunk(bins: TileBins, tiles, k, means2d, conics, opac, values):
    """Gaussian data of the k-th chunk of the given tiles: ids (G,B), a (G,B) validity mask, params."""
    b = jnp.arange(CHUNK_SIZE, dtype=jnp.int32)
    pos = k * CHUNK_SIZE + b[None, :]  # (1, B)
    valid = pos < bins.tile_count[tiles][:, None]  # (G, B)
    slot = jnp.where(valid, bins.tile_start[tiles][:, None] + pos, 0)
    gid = bins.gaussian_ids[slot]
    return gid, valid, means2d[gid], conics[gid], opac[gid], values[gid]


def _alphas(pix, inside, valid, m2d, con, op):
    """alpha (T,P,B) with the clamp and the 1/255 floor, the Gaussian factor, and pair offsets."""
    dx = pix[:, :, None, 0] - m2d[:, None, :, 0]  # (T, P, B)
    dy = pix[:, :, None, 1] - m2d[:, None, :, 1]
    a, b, c = con[:, None, :, 0], con[:, None, :, 1], con[:, None, :, 2]
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    gauss = jnp.exp(jnp.minimum(power, 0.0))
    raw = op[:, None, :] * gauss
    keep = (power <= 0.0) & (raw >= ALPHA_MIN) & valid[:, None, :] & inside[:, :, None]
    alpha = jnp.where(keep, jnp.minimum(raw, ALPHA_MAX), 0.0)
    return alpha, keep, raw, gauss, dx, dy


def _transmittance(alpha, t_carry, tri):
    """T before each Gaussian, T after it, and the inclusion mask (transmittance floor)."""
    one_minus = 1.0 - alpha
    incl = jnp.einsum("tpb,bc->tpc", jnp.log(one_minus), tri)  # (T, P, B)
    t_after = t_carry[:, :, None] * jnp.exp(incl)
    t_before = t_after / one_minus  # alpha <= 0.99 keeps this well conditioned
    include = t_after >= TRANSMITTANCE_MIN
    return t_before, t_after, include


def _n_steps_needed(bins: TileBins, tiles, k, t_full):
    live = jnp.any(t_full >= TRANSMITTANCE_MIN, axis=1) & (k * CHUNK_SIZE < bins.tile_count[tiles])
    return jnp.any(live)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def composite(means2d, conics, opac, values, bins: TileBins, width: int, height: int):
    """Front-to-back compositing of per-Gaussian ``values`` (N, Ch).

    Returns the accumulated values (H, W, Ch) = sum_i w_i v_i and the final transmittance
    (H, W), with w_i = alpha_i T_i and the 3DGS stopping rule.
    """
    acc, t_final, _ = _composite_fwd_impl(means2d, conics, opac, values, bins, width, height)
    return acc, t_final


def _composite_fwd_impl(means2d, conics, opac, values, bins, width, height):
    groups = _tile_groups(bins)
    bins = _padded(bins)
    ch = values.shape[1]
    tri = _inclusive_cumsum_matrix(CHUNK_SIZE)
    n_pix = TILE_SIZE * TILE_SIZE

    def group(tiles):
        pix, inside = _pixel_coords(tiles, width, height)

        def cond(state):
            k, t_full, _, _ = state
            return _n_steps_needed(bins, tiles, k, t_full)

        def body(state):
            k, t_full, t_act, acc = state
            _, valid, m2d, con, op, val = _chunk(bins, tiles, k, means2d, conics, opac, values)
            alpha, _, _, _, _, _ = _alphas(pix, inside, valid, m2d, con, op)
            t_before, t_after, include = _transmittance(alpha, t_full, tri)
            w = jnp.where(include, alpha * t_before, 0.0)  # (G, P, B)
            acc = acc + jnp.einsum("tpb,tbc->tpc", w, val)
            # the pixel's real transmittance is the last T_after that passed the floor
            # (inclusion is monotone along a pixel's list, so that is the smallest included T_after)
            t_act = jnp.where(jnp.any(include, -1), jnp.min(jnp.where(include, t_after, 1.0), -1), t_act)
            return k + 1, t_after[:, :, -1], t_act, acc

        ones = jnp.ones((TILE_GROUP, n_pix), jnp.float32)
        init = (jnp.int32(0), ones, ones, jnp.zeros((TILE_GROUP, n_pix, ch), jnp.float32))
        _, _, t_act, acc = jax.lax.while_loop(cond, body, init)
        return acc, t_act

    # independent loops over disjoint sets of groups: XLA's CPU runtime runs them concurrently
    parts = [jax.lax.map(group, gs) for gs in _streams(groups)]
    acc_g = jnp.concatenate([a for a, _ in parts])  # (Q, G, P, Ch)
    t_g = jnp.concatenate([t for _, t in parts])  # (Q, G, P)
    groups = jnp.concatenate(_streams(groups))
    n_tiles = bins.tile_count.shape[0]  # includes the padding tile
    flat = groups.reshape(-1)
    acc = jnp.zeros((n_tiles, n_pix, ch), jnp.float32).at[flat].set(acc_g.reshape(-1, n_pix, ch))[:-1]
    t_act = jnp.ones((n_tiles, n_pix), jnp.float32).at[flat].set(t_g.reshape(-1, n_pix))[:-1]
    return tiles_to_image(acc, width, height), tiles_to_image(t_act, width, height), None


def _composite_fwd(means2d, conics, opac, values, bins, width, height):
    acc, t_final, _ = _composite_fwd_impl(means2d, conics, opac, values, bins, width, height)
    return (acc, t_final), (means2d, conics, opac, values, bins, acc, t_final)


def _composite_bwd(width, height, res, cts):
    means2d, conics, opac, values, bins, acc_img, t_img = res
    g_acc_img, g_t_img = cts
    groups = _tile_groups(bins)
    bins = _padded(bins)
    n = means2d.shape[0]
    ch = values.shape[1]
    tri = _inclusive_cumsum_matrix(CHUNK_SIZE)
    n_pix = TILE_SIZE * TILE_SIZE

    def tiles_of(img):  # (H, W, ...) -> (n_tiles + 1, P, ...), the padding tile zero
        x = image_to_tiles(img, width, height)
        return jnp.concatenate([x, jnp.zeros((1,) + x.shape[1:], x.dtype)])

    g_acc_all = tiles_of(g_acc_img)  # (T+1, P, Ch)
    g_total_all = jnp.sum(g_acc_all * tiles_of(acc_img), -1)  # g . C_final
    g_tfin_all = tiles_of(g_t_img) * tiles_of(t_img)  # dL/dT_final * T_final

    def group(grads, tiles):
        pix, inside = _pixel_coords(tiles, width, height)
        g_acc, g_total, g_tfin = g_acc_all[tiles], g_total_all[tiles], g_tfin_all[tiles]

        def cond(state):
            k, t_full = state[0], state[1]
            return _n_steps_needed(bins, tiles, k, t_full)

        def body(state):
            k, t_full, prefix, (gm, gc, go, gv) = state
            gid, valid, m2d, con, op, val = _chunk(bins, tiles, k, means2d, conics, opac, values)
            alpha, keep, raw, gauss, dx, dy = _alphas(pix, inside, valid, m2d, con, op)
            t_before, t_after, include = _transmittance(alpha, t_full, tri)
            w = jnp.where(include, alpha * t_before, 0.0)
            gdotv = jnp.einsum("tpc,tbc->tpb", g_acc, val)  # g . v_i at every pixel
            prefix_incl = prefix[:, :, None] + jnp.einsum("tpb,bc->tpc", w * gdotv, tri)
            # dL/da_i = T_i g.v_i - (g.C_final - sum_{j<=i} w_j g.v_j + dL/dT_fin T_fin) / (1 - a_i);
            # the colour behind i is the final colour minus the prefix: no per-pixel list is kept
            d_alpha = t_before * gdotv - (g_total[:, :, None] - prefix_incl + g_tfin[:, :, None]) / (1.0 - alpha)
            d_alpha = jnp.where(keep & include & (raw <= ALPHA_MAX), d_alpha, 0.0)
            d_op = jnp.sum(d_alpha * gauss, 1)  # (G, B)
            d_pow = d_alpha * alpha  # d alpha / d power = alpha where unclamped
            a, b, c = con[:, None, :, 0], con[:, None, :, 1], con[:, None, :, 2]
            d_mx = jnp.sum(d_pow * (a * dx + b * dy), 1)
            d_my = jnp.sum(d_pow * (b * dx + c * dy), 1)
            d_con = jnp.stack([jnp.sum(d_pow * (-0.5 * dx * dx), 1), jnp.sum(d_pow * (-dx * dy), 1),
                               jnp.sum(d_pow * (-0.5 * dy * dy), 1)], -1)
            d_val = jnp.einsum("tpb,tpc->tbc", w, g_acc)
            ids = jnp.where(valid, gid, n).reshape(-1)  # invalid slots scatter out of range: dropped
            gm = gm.at[ids].add(jnp.stack([d_mx, d_my], -1).reshape(-1, 2), mode="drop")
            gc = gc.at[ids].add(d_con.reshape(-1, 3), mode="drop")
            go = go.at[ids].add(d_op.reshape(-1), mode="drop")
            gv = gv.at[ids].add(d_val.reshape(-1, ch), mode="drop")
            return k + 1, t_after[:, :, -1], prefix_incl[:, :, -1], (gm, gc, go, gv)

        init = (jnp.int32(0), jnp.ones((TILE_GROUP, n_pix), jnp.float32),
                jnp.zeros((TILE_GROUP, n_pix), jnp.float32), grads)
        return jax.lax.while_loop(cond, body, init)[3], None

    zeros = (jnp.zeros((n, 2), jnp.float32), jnp.zeros((n, 3), jnp.float32), jnp.zeros((n,), jnp.float32),
             jnp.zeros((n, ch), jnp.float32))
    sums = [jax.lax.scan(group, zeros, gs)[0] for gs in _streams(groups)]  # run concurrently
    gm, gc, go, gv = (sum(parts) for parts in zip(*sums))
    return gm, gc, go, gv, None  # the integer bins get no cotangent


composite.defvjp(_composite_fwd, _composite_bwd)
