"""Numba kernels of the CPU splat renderer (see `singer.sim.render` for the image model).

Three kernels per frame, kept few because each parallel kernel costs seconds to compile the
first time (they are cached on disk afterwards):

1. `project_gaussians` (parallel over Gaussians): EWA projection, culling, per-view SH
   colour, screen rectangle of 16x16 tiles; one packed 16-float record per Gaussian so the
   compositor touches one cache line per Gaussian.
2. `bin_gaussians` (serial, cheap): compact the visible Gaussians, LSD radix sort them by
   depth (stable, so ties keep index order), then count / prefix-sum / fill per-tile id
   lists in that order, which leaves every tile's list already depth sorted.
3. `composite_tiles` (parallel over tiles): front-to-back compositing, Gaussian-outer and
   row-inner: each tile row a splat can reach (alpha >= 1/255) is one branch-free 16-pixel
   loop that LLVM vectorizes, and a tile stops once all its pixels are saturated.

Both parallel kernels also come as `*_serial` builds (same code, no threading layer) for
one-thread rendering: numba's OpenMP layer cannot run in a process forked after it started,
and worker pools fork; the serial builds work there and skip the launch cost. The per-tile
work lives in `_composite_tile`, compiled once and called by both compositing kernels.
"""

from __future__ import annotations

import math
import types

import numpy as np
from numba import get_thread_id, njit, prange

TILE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
TRANSMITTANCE_MIN = 1e-4
DILATION_PX = 0.3
FOV_CLAMP = 1.3

# Record columns (float32): one row of 16 floats = 64 bytes = one cache line.
R_PX, R_PY, R_CA, R_CB, R_CC, R_OPACITY, R_R, R_G, R_B, R_DEPTH, R_LABEL, R_EX, R_EY, R_POWER_MIN = range(14)
RECORD_WIDTH = 16

# Exact-arithmetic-preserving fast-math flags: no 'nnan'/'ninf', the code relies on neither.
FASTMATH = {"contract", "arcp", "nsz", "afn", "reassoc"}

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2_0 = 1.0925484305920792
SH_C2_1 = -1.0925484305920792
SH_C2_2 = 0.31539156525252005
SH_C2_3 = -1.0925484305920792
SH_C2_4 = 0.5462742152960396
SH_C3_0 = -0.5900435899266435
SH_C3_1 = 2.890611442640554
SH_C3_2 = -0.4570457994644658
SH_C3_3 = 0.3731763325901154
SH_C3_4 = -0.4570457994644658
SH_C3_5 = 1.445305721320277
SH_C3_6 = -0.5900435899266435


@njit(cache=True, fastmath=FASTMATH, inline="always")
def _sh_channel(sh, i, ch, degree, x, y, z):
    """One colour channel of the degree-`degree` SH expansion in unit direction (x, y, z)."""
    value = SH_C0 * sh[i, 0, ch]
    if degree > 0:
        value += -SH_C1 * y * sh[i, 1, ch] + SH_C1 * z * sh[i, 2, ch] - SH_C1 * x * sh[i, 3, ch]
        if degree > 1:
            xx = x * x
            yy = y * y
            zz = z * z
            value += (SH_C2_0 * x * y * sh[i, 4, ch] + SH_C2_1 * y * z * sh[i, 5, ch]
                      + SH_C2_2 * (2.0 * zz - xx - yy) * sh[i, 6, ch]
                      + SH_C2_3 * x * z * sh[i, 7, ch] + SH_C2_4 * (xx - yy) * sh[i, 8, ch])
            if degree > 2:
                value += (SH_C3_0 * y * (3.0 * xx - yy) * sh[i, 9, ch]
                          + SH_C3_1 * x * y * z * sh[i, 10, ch]
                          + SH_C3_2 * y * (4.0 * zz - xx - yy) * sh[i, 11, ch]
                          + SH_C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[i, 12, ch]
                          + SH_C3_4 * x * (4.0 * zz - xx - yy) * sh[i, 13, ch]
                          + SH_C3_5 * z * (xx - yy) * sh[i, 14, ch]
                          + SH_C3_6 * x * (xx - 3.0 * yy) * sh[i, 15, ch])
    return max(value + 0.5, 0.0)


def _project_gaussians(means, cov3d, opacity, power_min, colors, sh, sh_degree, labels,
                      r_cw, cam_pos, intrinsics, width, height, near, far,
                      tiles_x, tiles_y, records, depth, rects, tile_counts):
    """Project every Gaussian; `tile_counts[i] = 0` marks a culled one.

    intrinsics = (fx, fy, cx, cy). cov3d rows: xx, xy, xz, yy, yz, zz (world frame).
    power_min[i] = ln(1 / (255 opacity)): the exponent below which alpha < 1/255.
    """
    fx = intrinsics[0]
    fy = intrinsics[1]
    cx = intrinsics[2]
    cy = intrinsics[3]
    lim_x = FOV_CLAMP * 0.5 * width / fx
    lim_y = FOV_CLAMP * 0.5 * height / fy
    r00 = r_cw[0, 0]
    r01 = r_cw[0, 1]
    r02 = r_cw[0, 2]
    r10 = r_cw[1, 0]
    r11 = r_cw[1, 1]
    r12 = r_cw[1, 2]
    r20 = r_cw[2, 0]
    r21 = r_cw[2, 1]
    r22 = r_cw[2, 2]
    n = means.shape[0]
    for i in prange(n):
        tile_counts[i] = 0
        # A Gaussian this faint never reaches alpha 1/255 anywhere.
        if power_min[i] >= 0.0:
            continue
        wx = means[i, 0] - cam_pos[0]
        wy = means[i, 1] - cam_pos[1]
        wz = means[i, 2] - cam_pos[2]
        tz = r20 * wx + r21 * wy + r22 * wz
        if tz <= near or tz > far:
            continue
        tx = r00 * wx + r01 * wy + r02 * wz
        ty = r10 * wx + r11 * wy + r12 * wz
        inv_z = 1.0 / tz
        px = fx * tx * inv_z + cx
        py = fy * ty * inv_z + cy
        # Jacobian of the perspective map at the mean, with x/z, y/z clamped to 1.3x the
        # FOV as in the reference 3DGS rasterizer (keeps off-screen splats from exploding).
        cx_ratio = min(lim_x, max(-lim_x, tx * inv_z))
        cy_ratio = min(lim_y, max(-lim_y, ty * inv_z))
        j00 = fx * inv_z
        j02 = -fx * cx_ratio * inv_z
        j11 = fy * inv_z
        j12 = -fy * cy_ratio * inv_z
        # T = J @ R_cw (2x3)
        t00 = j00 * r00 + j02 * r20
        t01 = j00 * r01 + j02 * r21
        t02 = j00 * r02 + j02 * r22
        t10 = j11 * r10 + j12 * r20
        t11 = j11 * r11 + j12 * r21
        t12 = j11 * r12 + j12 * r22
        s_xx = cov3d[i, 0]
        s_xy = cov3d[i, 1]
        s_xz = cov3d[i, 2]
        s_yy = cov3d[i, 3]
        s_yz = cov3d[i, 4]
        s_zz = cov3d[i, 5]
        # U = T @ Sigma (2x3), then cov2d = U @ T^T
        u00 = t00 * s_xx + t01 * s_xy + t02 * s_xz
        u01 = t00 * s_xy + t01 * s_yy + t02 * s_yz
        u02 = t00 * s_xz + t01 * s_yz + t02 * s_zz
        u10 = t10 * s_xx + t11 * s_xy + t12 * s_xz
        u11 = t10 * s_xy + t11 * s_yy + t12 * s_yz
        u12 = t10 * s_xz + t11 * s_yz + t12 * s_zz
        a = u00 * t00 + u01 * t01 + u02 * t02 + DILATION_PX
        b = u00 * t10 + u01 * t11 + u02 * t12
        c = u10 * t10 + u11 * t11 + u12 * t12 + DILATION_PX
        det = a * c - b * b
        if not det > 0.0:  # also rejects NaN
            continue
        inv_det = 1.0 / det
        mid = 0.5 * (a + c)
        lambda_max = mid + math.sqrt(max(0.1, mid * mid - det))
        radius = math.ceil(3.0 * math.sqrt(lambda_max))
        # Tile rectangle [x0, x1) x [y0, y1), as the reference getRect (clamped first so
        # huge off-screen coordinates never overflow the integer conversion).
        x0 = int(min(float(tiles_x), max(0.0, (px - radius) / TILE)))
        x1 = int(min(float(tiles_x), max(0.0, (px + radius + TILE - 1) / TILE)))
        y0 = int(min(float(tiles_y), max(0.0, (py - radius) / TILE)))
        y1 = int(min(float(tiles_y), max(0.0, (py + radius + TILE - 1) / TILE)))
        count = (x1 - x0) * (y1 - y0)
        if count <= 0:
            continue
        if sh_degree > 0:
            dn = 1.0 / math.sqrt(wx * wx + wy * wy + wz * wz)
            dx = wx * dn
            dy = wy * dn
            dz = wz * dn
            cr = _sh_channel(sh, i, 0, sh_degree, dx, dy, dz)
            cg = _sh_channel(sh, i, 1, sh_degree, dx, dy, dz)
            cb = _sh_channel(sh, i, 2, sh_degree, dx, dy, dz)
        else:
            cr = colors[i, 0]
            cg = colors[i, 1]
            cb = colors[i, 2]
        # Half-extents of the ellipse where alpha can reach 1/255: d^T conic d <= 2 ln(255 o)
        # spans sqrt(2 ln(255 o) * cov_xx) in x. A hair of margin keeps it conservative.
        reach = -2.0 * power_min[i]
        records[i, R_PX] = px
        records[i, R_PY] = py
        records[i, R_CA] = c * inv_det
        records[i, R_CB] = -b * inv_det
        records[i, R_CC] = a * inv_det
        records[i, R_OPACITY] = opacity[i]
        records[i, R_R] = cr
        records[i, R_G] = cg
        records[i, R_B] = cb
        records[i, R_DEPTH] = tz
        records[i, R_LABEL] = labels[i]
        records[i, R_EX] = math.sqrt(reach * a) * 1.0001 + 1e-3
        records[i, R_EY] = math.sqrt(reach * c) * 1.0001 + 1e-3
        records[i, R_POWER_MIN] = power_min[i]
        depth[i] = tz
        rects[i, 0] = x0
        rects[i, 1] = y0
        rects[i, 2] = x1
        rects[i, 3] = y1
        tile_counts[i] = count


@njit(cache=True)
def bin_gaussians(tile_counts, rects, depth_bits, tiles_x, visible, scratch, histogram,
                  tile_offsets, tile_cursor, tile_ids):
    """Fill `tile_ids[tile_offsets[t]:tile_offsets[t+1]]` with tile t's Gaussians, near first.

    depth_bits: the float32 depths viewed as uint32 (positive floats order like their bits).
    Returns the number of visible Gaussians.
    """
    n = tile_counts.shape[0]
    n_visible = 0
    for i in range(n):
        if tile_counts[i] > 0:
            visible[n_visible] = i
            n_visible += 1
    # LSD radix sort, 11 bits a pass; a pass where every key shares the digit is skipped
    # (depths within a room share the exponent, so usually only two passes run).
    src = visible
    dst = scratch
    for shift in (0, 11, 22):
        histogram[:] = 0
        for k in range(n_visible):
            histogram[(depth_bits[src[k]] >> shift) & 2047] += 1
        if n_visible == 0 or histogram[(depth_bits[src[0]] >> shift) & 2047] == n_visible:
            continue
        total = 0
        for d in range(2048):
            h = histogram[d]
            histogram[d] = total
            total += h
        for k in range(n_visible):
            g = src[k]
            d = (depth_bits[g] >> shift) & 2047
            dst[histogram[d]] = g
            histogram[d] += 1
        src, dst = dst, src
    num_tiles = tile_offsets.shape[0] - 1
    tile_cursor[:] = 0
    for k in range(n_visible):
        g = src[k]
        for ty in range(rects[g, 1], rects[g, 3]):
            row = ty * tiles_x
            for tx in range(rects[g, 0], rects[g, 2]):
                tile_cursor[row + tx] += 1
    total = 0
    for t in range(num_tiles):
        tile_offsets[t] = total
        total += tile_cursor[t]
        tile_cursor[t] = tile_offsets[t]
    tile_offsets[num_tiles] = total
    for k in range(n_visible):
        g = src[k]
        for ty in range(rects[g, 1], rects[g, 3]):
            row = ty * tiles_x
            for tx in range(rects[g, 0], rects[g, 2]):
                t = row + tx
                tile_ids[tile_cursor[t]] = g
                tile_cursor[t] += 1
    return n_visible


@njit(cache=True, fastmath=FASTMATH, inline="always")
def _exp_nonpositive(power):
    """exp(power) for power in [-10, 0] (float32, relative error < 3e-6), branch-free so
    the pixel loop vectorizes (numba has no vector exp here): exp(p/16)^16, degree-9 Taylor."""
    y = max(power, np.float32(-10.0)) * np.float32(1.0 / 16.0)
    v = np.float32(1.0 / 362880.0)
    v = v * y + np.float32(1.0 / 40320.0)
    v = v * y + np.float32(1.0 / 5040.0)
    v = v * y + np.float32(1.0 / 720.0)
    v = v * y + np.float32(1.0 / 120.0)
    v = v * y + np.float32(1.0 / 24.0)
    v = v * y + np.float32(1.0 / 6.0)
    v = v * y + np.float32(0.5)
    v = v * y + np.float32(1.0)
    v = v * y + np.float32(1.0)
    v = v * v
    v = v * v
    v = v * v
    return v * v


# Rows of the per-thread tile buffer (TILE rows, ACC_LABELS + L, TILE pixels).
ACC_TRANS, ACC_DONE, ACC_R, ACC_G, ACC_B, ACC_DEPTH, ACC_LABELS = range(7)


@njit(cache=True, fastmath=FASTMATH, inline="always")
def _composite_row(acc, ly, label_row, dx0, half_a, row_b, row_power, opacity, cr, cg, cb, z):
    """Blend one splat into the 16 pixels of tile row `ly`; returns how many pixels finished.

    Branch-free over a fixed 16 pixels with constant offsets, so LLVM vectorizes it (two
    8-lane float32 vectors; narrower spans with a runtime start measured slower, as LLVM
    then unrolls or guards them instead). Pixels the splat does not reach get
    alpha < 1/255 and are skipped by the same test as the reference.
    """
    finished = np.float32(0.0)
    for i in range(TILE):
        dx = dx0 + np.float32(i)
        power = half_a * dx * dx + row_b * dx + row_power
        a = opacity * _exp_nonpositive(power)
        a = a if a < np.float32(ALPHA_MAX) else np.float32(ALPHA_MAX)
        trans = acc[ly, ACC_TRANS, i]
        done = acc[ly, ACC_DONE, i]
        ok = (power <= np.float32(0.0)) & (a >= np.float32(ALPHA_MIN)) & (done == np.float32(0.0))
        next_trans = trans - trans * a
        stop = ok & (next_trans < np.float32(TRANSMITTANCE_MIN))
        add = ok & (next_trans >= np.float32(TRANSMITTANCE_MIN))
        w = a * trans if add else np.float32(0.0)
        acc[ly, ACC_TRANS, i] = next_trans if add else trans
        acc[ly, ACC_DONE, i] = np.float32(1.0) if stop else done
        acc[ly, ACC_R, i] += w * cr
        acc[ly, ACC_G, i] += w * cg
        acc[ly, ACC_B, i] += w * cb
        acc[ly, ACC_DEPTH, i] += w * z
        acc[ly, label_row, i] += w
        finished += np.float32(1.0) if stop else np.float32(0.0)
    return finished


@njit(cache=True, fastmath=FASTMATH)
def _composite_tile(t, acc, row_alive, used, records, tile_offsets, tile_ids, tiles_x,
                    background, rgb, depth, alpha, label_weights):
    """Composite tile t; acc, row_alive, used: this thread's scratch (see composite_tiles)."""
    height = rgb.shape[0]
    width = rgb.shape[1]
    n_labels = label_weights.shape[2]
    ty = t // tiles_x
    tx = t - ty * tiles_x
    x_begin = tx * TILE
    y_begin = ty * TILE
    x_end = min(x_begin + TILE, width)
    y_end = min(y_begin + TILE, height)
    # Label rows are cleared on first use only: a tile usually sees a few labels.
    acc[:, ACC_TRANS, :] = 1.0
    acc[:, ACC_DONE:ACC_LABELS, :] = 0.0
    used[:] = False
    # Pixels past the image edge start "done" so they never hold the tile open.
    for ly in range(TILE):
        for lx in range(TILE):
            if y_begin + ly >= height or x_begin + lx >= width:
                acc[ly, ACC_DONE, lx] = 1.0
    for ly in range(TILE):
        row_alive[ly] = np.float32(max(0, x_end - x_begin)) if y_begin + ly < height else 0.0
    alive = np.float32((x_end - x_begin) * (y_end - y_begin))
    for k in range(tile_offsets[t], tile_offsets[t + 1]):
        g = tile_ids[k]
        px = records[g, R_PX]
        py = records[g, R_PY]
        ex = records[g, R_EX]
        ey = records[g, R_EY]
        # Skip splats whose alpha >= 1/255 ellipse misses this tile entirely.
        if px + ex < x_begin or px - ex > x_begin + TILE - 1:
            continue
        gy0 = max(y_begin, int(math.ceil(py - ey)))
        gy1 = min(y_end, int(math.floor(py + ey)) + 1)
        if gy0 >= gy1:
            continue
        half_a = np.float32(-0.5) * records[g, R_CA]
        cb = records[g, R_CB]
        half_c = np.float32(-0.5) * records[g, R_CC]
        opacity = records[g, R_OPACITY]
        label = int(records[g, R_LABEL])
        label_row = ACC_LABELS + label
        if not used[label]:
            used[label] = True
            acc[:, label_row, :] = 0.0
        dx0 = np.float32(x_begin) - px
        # Row by row, the x interval where power >= power_min (alpha can reach 1/255):
        # roots of half_a dx^2 + row_b dx + row_power - power_min, widened a little.
        reach = records[g, R_POWER_MIN] - np.float32(1e-3)
        inv_2a = np.float32(0.5) / half_a
        for y in range(gy0, gy1):
            dy = np.float32(y) - py
            row_b = -cb * dy
            row_power = half_c * dy * dy
            disc = row_b * row_b - np.float32(4.0) * half_a * (row_power - reach)
            if disc < 0.0:
                continue
            root = math.sqrt(disc)
            # inv_2a < 0, so (-row_b + root) * inv_2a is the left end.
            left = (root - row_b) * inv_2a - dx0 - np.float32(0.01)
            right = (-root - row_b) * inv_2a - dx0 + np.float32(0.01)
            if left > TILE - 1 or right < 0.0:
                continue
            ly = y - y_begin
            if row_alive[ly] == 0.0:
                continue
            finished = _composite_row(acc, ly, label_row, dx0, half_a, row_b, row_power,
                                      opacity, records[g, R_R], records[g, R_G],
                                      records[g, R_B], records[g, R_DEPTH])
            row_alive[ly] -= finished
            alive -= finished
        if alive <= 0.0:
            break
    for y in range(y_begin, y_end):
        ly = y - y_begin
        label_weights[y, x_begin:x_end, :] = 0.0
        for x in range(x_begin, x_end):
            lx = x - x_begin
            trans = acc[ly, ACC_TRANS, lx]
            covered = 1.0 - trans
            rgb[y, x, 0] = min(1.0, max(0.0, acc[ly, ACC_R, lx] + background[0] * trans))
            rgb[y, x, 1] = min(1.0, max(0.0, acc[ly, ACC_G, lx] + background[1] * trans))
            rgb[y, x, 2] = min(1.0, max(0.0, acc[ly, ACC_B, lx] + background[2] * trans))
            # Expected depth of what was hit, normalized by its alpha (gsplat's "ED").
            depth[y, x] = acc[ly, ACC_DEPTH, lx] / covered if covered > 0.0 else 0.0
            alpha[y, x] = covered
        for label in range(n_labels):
            if used[label]:
                for x in range(x_begin, x_end):
                    label_weights[y, x, label] = acc[ly, ACC_LABELS + label, x - x_begin]


@njit(parallel=True, cache=True)
def composite_tiles(records, tile_offsets, tile_ids, tile_order, tiles_x, background, rgb, depth,
                    alpha, label_weights, scratch, row_alive_scratch, labels_used_scratch):
    """Front-to-back compositing of every tile into the (fully overwritten) outputs.

    rgb (H, W, 3); depth (H, W): expected depth of the contributing splats (0 where none
    did); alpha (H, W) = 1 - transmittance; label_weights (H, W, L): sum of alpha*T per
    label. scratch (threads, TILE, ACC_LABELS + L, TILE) float32: one tile's sums per
    thread, laid out row by row so the 16-pixel loop has constant offsets (SIMD);
    row_alive_scratch (threads, >= TILE) float32: unfinished pixels per tile row;
    labels_used_scratch (threads, >= L) bool: labels seen in the current tile.
    tile_order: a fixed shuffle of the tiles. numba's OpenMP layer hands each thread one
    contiguous block of the prange (chunk size settings do not change that), so shuffling
    spreads costly tiles (a near wall) over the threads instead of giving one thread the
    top half of the image.
    """
    for k in prange(tile_order.shape[0]):
        slot = get_thread_id()
        _composite_tile(tile_order[k], scratch[slot], row_alive_scratch[slot],
                        labels_used_scratch[slot], records, tile_offsets, tile_ids, tiles_x,
                        background, rgb, depth, alpha, label_weights)


@njit(cache=True)
def composite_tiles_serial(records, tile_offsets, tile_ids, tile_order, tiles_x, background, rgb,
                           depth, alpha, label_weights, scratch, row_alive_scratch,
                           labels_used_scratch):
    """`composite_tiles` on the calling thread only, with scratch slot 0. It must not call
    get_thread_id: loaded from the cache, that needs the threading layer started."""
    for k in range(tile_order.shape[0]):
        _composite_tile(tile_order[k], scratch[0], row_alive_scratch[0], labels_used_scratch[0],
                        records, tile_offsets, tile_ids, tiles_x, background, rgb, depth,
                        alpha, label_weights)


def _renamed(func, suffix):
    """A copy of `func` under another qualified name, so numba caches it separately
    (numba's cache is keyed by qualified name and bytecode, not by the `parallel` flag).
    Only for kernels that do not call get_thread_id (see composite_tiles_serial)."""
    clone = types.FunctionType(func.__code__, func.__globals__, func.__name__ + suffix,
                               func.__defaults__, func.__closure__)
    clone.__qualname__ = func.__qualname__ + suffix
    clone.__module__ = func.__module__
    clone.__doc__ = func.__doc__
    return clone


project_gaussians = njit(parallel=True, cache=True, fastmath=FASTMATH)(_project_gaussians)
project_gaussians_serial = njit(cache=True, fastmath=FASTMATH)(_renamed(_project_gaussians, "_serial"))
