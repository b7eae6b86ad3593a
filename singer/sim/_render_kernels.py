"""Numba kernels of the CPU splat renderer (see `singer.sim.render` for the image model).

Per frame:

0. `cull_frame` (serial, optional): test the blocks of the scene's spatial index (built once
   by `singer.sim.render.build_cull_index`) against the view frustum, padded so that no
   Gaussian the projection would keep is dropped (see `cull_frame`), and write the members
   of the surviving blocks to a candidate list in ascending Gaussian index, through a
   bitmap. Without culling the candidates are all Gaussians.
1. `project_gaussians` (parallel over candidates): EWA projection, culling, per-view SH
   colour, screen rectangle of 16x16 tiles; one packed 16-float record per candidate (slot k
   of the candidate list, so the records of a culled frame are packed) so the compositor
   touches one cache line per Gaussian. The per-Gaussian work is `_project_range`.
2. `bin_gaussians` (serial, cheap): compact the visible candidates (in candidate order, which
   is index order), LSD radix sort them by depth (stable, so ties keep index order), then
   count / prefix-sum / fill per-tile lists in that order, which leaves every tile's list
   depth sorted. Culling only removes Gaussians that would not be visible, and keeps the
   others in the same relative order, so the tile lists and hence every composited pixel
   are bit-for-bit those of the unculled frame.
3. `composite_tiles` (parallel over tiles): front-to-back compositing, Gaussian-outer and
   row-inner: a splat's alphas on each tile row it can reach (alpha >= 1/255), then its
   blend into those rows, each a branch-free 16-pixel loop that LLVM vectorizes; a tile
   stops once all its pixels are saturated.

`render_frames` runs steps 0-3 for a batch of cameras, parallel over frames (each frame
serial on one thread with its own scratch slot, `_render_frame`), for the closed-loop
simulator's many drones; one-frame renders with one thread use it too.

The parallel kernels also come as `*_serial` builds (same code, no threading layer) for
one-thread rendering: numba's OpenMP layer cannot run in a process forked after it started,
and worker pools fork; the serial builds work there and skip the launch cost. The
per-Gaussian and per-tile work (`_project_range`, `_composite_tile`) are compiled once and
called by every kernel, so all paths give the same bits.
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
# Splats inside a tile's columns skip the per-row span test (`_composite_tile`); a switch so a
# test can compile the kernel without it and compare the bits.
SKIP_SPAN_TEST_INSIDE = True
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


@njit(cache=True, fastmath=FASTMATH)
def _project_range(cands, k0, k1, means, cov3d, opacity, power_min, colors, sh, sh_degree,
                   labels, r_cw, cam_pos, intrinsics, width, height, near, far,
                   tiles_x, tiles_y, records, depth, rects, tile_counts):
    """Project Gaussians i = cands[k], k in [k0, k1), into slot k of the per-frame arrays
    (`tile_counts[k] = 0` marks a culled one); returns the sum of their tile counts.

    intrinsics = (fx, fy, cx, cy). cov3d rows: xx, xy, xz, yy, yz, zz (world frame).
    power_min[i] = ln(1 / (255 opacity)): the exponent below which alpha < 1/255.
    Every kernel projects through this one function (one call per frame or per chunk, so
    the per-Gaussian code is the same everywhere). `cull_frame` bounds the visibility
    test below; keep the two in step.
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
    entries = 0
    for k in range(k0, k1):
        i = cands[k]
        tile_counts[k] = 0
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
        records[k, R_PX] = px
        records[k, R_PY] = py
        records[k, R_CA] = c * inv_det
        records[k, R_CB] = -b * inv_det
        records[k, R_CC] = a * inv_det
        records[k, R_OPACITY] = opacity[i]
        records[k, R_R] = cr
        records[k, R_G] = cg
        records[k, R_B] = cb
        records[k, R_DEPTH] = tz
        records[k, R_LABEL] = labels[i]
        records[k, R_EX] = math.sqrt(reach * a) * 1.0001 + 1e-3
        records[k, R_EY] = math.sqrt(reach * c) * 1.0001 + 1e-3
        records[k, R_POWER_MIN] = power_min[i]
        depth[k] = tz
        rects[k, 0] = x0
        rects[k, 1] = y0
        rects[k, 2] = x1
        rects[k, 3] = y1
        tile_counts[k] = count
        entries += count
    return entries


def _project_gaussians(cands, n_cand, n_chunks, means, cov3d, opacity, power_min, colors, sh,
                       sh_degree, labels, r_cw, cam_pos, intrinsics, width, height, near, far,
                       tiles_x, tiles_y, records, depth, rects, tile_counts):
    """Project candidates cands[:n_cand] (ascending Gaussian indices) into slots 0..n_cand-1,
    in n_chunks contiguous chunks (parallel); returns the number of tile entries."""
    entries = 0
    for c in prange(n_chunks):
        entries += _project_range(cands, c * n_cand // n_chunks, (c + 1) * n_cand // n_chunks,
                                  means, cov3d, opacity, power_min, colors, sh, sh_degree, labels,
                                  r_cw, cam_pos, intrinsics, width, height, near, far, tiles_x,
                                  tiles_y, records, depth, rects, tile_counts)
    return entries


@njit(cache=True)
def bin_gaussians(tile_counts, rects, depth_bits, n, tiles_x, visible, scratch, histogram,
                  tile_offsets, tile_cursor, tile_ids):
    """Fill `tile_ids[tile_offsets[t]:tile_offsets[t+1]]` with tile t's record slots (of the
    first n), near first.

    depth_bits: the float32 depths viewed as uint32 (positive floats order like their bits).
    visible, scratch: int64 scratch of >= n items. Returns the number of visible Gaussians.
    The sort moves items (depth bits << 32 | slot), so no pass gathers keys at random, and
    the tiles are counted in the sequential compaction pass (counts do not depend on order).
    """
    num_tiles = tile_offsets.shape[0] - 1
    tile_cursor[:] = 0
    n_visible = 0
    for i in range(n):
        if tile_counts[i] > 0:
            visible[n_visible] = (np.int64(depth_bits[i]) << 32) | i
            n_visible += 1
            for ty in range(rects[i, 1], rects[i, 3]):
                row = ty * tiles_x
                for tx in range(rects[i, 0], rects[i, 2]):
                    tile_cursor[row + tx] += 1
    # LSD radix sort on the depth bits, 11 bits a pass, stable (ties keep slot order, which
    # is index order); a pass where every key shares the digit is skipped (depths within a
    # room share the exponent, so usually only two passes run).
    src = visible
    dst = scratch
    for shift in (32, 43, 54):
        histogram[:] = 0
        for k in range(n_visible):
            histogram[(src[k] >> shift) & 2047] += 1
        if n_visible == 0 or histogram[(src[0] >> shift) & 2047] == n_visible:
            continue
        total = 0
        for d in range(2048):
            h = histogram[d]
            histogram[d] = total
            total += h
        for k in range(n_visible):
            item = src[k]
            d = (item >> shift) & 2047
            dst[histogram[d]] = item
            histogram[d] += 1
        src, dst = dst, src
    total = 0
    for t in range(num_tiles):
        tile_offsets[t] = total
        total += tile_cursor[t]
        tile_cursor[t] = tile_offsets[t]
    tile_offsets[num_tiles] = total
    for k in range(n_visible):
        g = src[k] & 0xFFFFFFFF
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


# Rows of the per-thread tile buffer (TILE rows, ACC_LABELS + L, TILE pixels). A pixel that
# is done (transmittance would fall under TRANSMITTANCE_MIN, or past the image edge) keeps
# its transmittance negated in ACC_TRANS: one row less to load and store per blend than a
# separate flag, and the sign flip is exact, so the output (its absolute value) keeps its bits.
ACC_TRANS, ACC_R, ACC_G, ACC_B, ACC_DEPTH, ACC_LABELS = range(6)


@njit(cache=True, fastmath=FASTMATH, inline="always")
def _row_alpha(alphas, r, dx0, half_a, row_b, row_power, opacity):
    """alphas[r, i]: one splat's alpha at pixel i of a tile row (0 where power > 0, which the
    blend's alpha >= 1/255 test then skips, as it skips pixels the splat does not reach).

    Branch-free over a fixed 16 pixels with constant offsets, so LLVM vectorizes it (two
    8-lane float32 vectors; narrower spans with a runtime start measured slower, as LLVM
    then unrolls or guards them instead).
    """
    for i in range(TILE):
        dx = dx0 + np.float32(i)
        power = half_a * dx * dx + row_b * dx + row_power
        a = opacity * _exp_nonpositive(power)
        a = a if a < np.float32(ALPHA_MAX) else np.float32(ALPHA_MAX)
        alphas[r, i] = a if power <= np.float32(0.0) else np.float32(0.0)


@njit(cache=True, fastmath=FASTMATH, inline="always")
def _blend_row(acc, ly, alphas, r, labelled, label_row, cr, cg, cb, z):
    """Blend one splat (its alphas[r]) into the 16 pixels of tile row `ly`; returns whether a
    pixel finished (rare: the caller then recounts the row, instead of every blend summing a
    count across its lanes). `labelled` is a constant at each call site, so each inlined copy
    is compiled without the test (see `_composite_tile`)."""
    stopped = False
    for i in range(TILE):
        a = alphas[r, i]
        trans = acc[ly, ACC_TRANS, i]  # negative once the pixel is done (see ACC_TRANS)
        ok = (a >= np.float32(ALPHA_MIN)) & (trans > np.float32(0.0))
        next_trans = trans - trans * a
        stop = ok & (next_trans < np.float32(TRANSMITTANCE_MIN))
        add = ok & (next_trans >= np.float32(TRANSMITTANCE_MIN))
        w = a * trans if add else np.float32(0.0)
        acc[ly, ACC_TRANS, i] = next_trans if add else (-trans if stop else trans)
        acc[ly, ACC_R, i] += w * cr
        acc[ly, ACC_G, i] += w * cg
        acc[ly, ACC_B, i] += w * cb
        acc[ly, ACC_DEPTH, i] += w * z
        if labelled:
            acc[ly, label_row, i] += w
        stopped = stopped | stop
    return stopped


@njit(cache=True, fastmath=FASTMATH, inline="always")
def _done_pixels(acc, ly):
    """Bit i set where pixel i of tile row `ly` is done (its transmittance negated)."""
    bits = 0
    for i in range(TILE):
        bits |= (1 << i) if acc[ly, ACC_TRANS, i] < np.float32(0.0) else 0
    return bits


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
    acc[:, ACC_R:ACC_LABELS, :] = 0.0
    used[:] = False
    # Pixels past the image edge start "done" so they never hold the tile open.
    for ly in range(TILE):
        for lx in range(TILE):
            if y_begin + ly >= height or x_begin + lx >= width:
                acc[ly, ACC_TRANS, lx] = -1.0
    for ly in range(TILE):
        row_alive[ly] = np.float32(max(0, x_end - x_begin)) if y_begin + ly < height else 0.0
    alive = np.float32((x_end - x_begin) * (y_end - y_begin))
    # One splat's alphas on the rows it reaches, and those rows: every alpha (the long,
    # dependent exp chain) is computed before any blend, so the rows' chains overlap in the
    # core instead of each waiting behind the previous row's blend (9-12 % faster on a Zen 2 core).
    alphas = np.empty((TILE, TILE), np.float32)
    rows = np.empty(TILE, np.int64)
    # Each row's done pixels as bits: a row whose pixels within a splat's reach are all done is
    # skipped (a done pixel keeps its bits whatever finite colour is blended into it: its
    # weight is 0). The reach here is a superset, by up to a column each side, of the columns
    # the splat's alpha >= 1/255 ellipse (or the row's span test) admits.
    done = np.empty(TILE, np.int64)
    for ly in range(TILE):
        done[ly] = _done_pixels(acc, ly)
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
        label_row = -1  # no label sums when the caller asked for none (label_weights (H, W, 0))
        if n_labels > 0:
            label = int(records[g, R_LABEL])
            label_row = ACC_LABELS + label
            if not used[label]:
                used[label] = True
                acc[:, label_row, :] = 0.0
        dx0 = np.float32(x_begin) - px
        # Row by row, the x interval where power >= power_min (alpha can reach 1/255):
        # roots of half_a dx^2 + row_b dx + row_power - power_min, widened a little. A splat
        # whose alpha >= 1/255 ellipse lies inside the tile's columns skips that test: the rows
        # it would drop are ones the splat does not reach, whose blend changes no pixel (every
        # lane fails alpha >= 1/255, with the 1e-3 margin of `reach` to spare; DILATION_PX > 0
        # keeps the terms of `power` small enough for float32 rounding to stay well inside it),
        # so only a square root and a few multiplies a row go, and the image keeps its bits.
        span_test = not (SKIP_SPAN_TEST_INSIDE and px - ex >= x_begin and px + ex <= x_begin + TILE - 1)
        reach = np.float32(0.0)
        inv_2a = np.float32(0.0)
        if span_test:
            reach = records[g, R_POWER_MIN] - np.float32(1e-3)
            inv_2a = np.float32(0.5) / half_a
        # The columns the splat can reach in any row (ex bounds its alpha >= 1/255 ellipse).
        lane_lo = max(0, int(math.floor(px - ex - np.float32(x_begin))))
        lane_hi = min(TILE - 1, int(math.ceil(px + ex - np.float32(x_begin))))
        n_rows = 0
        for y in range(gy0, gy1):
            ly = y - y_begin
            if row_alive[ly] == 0.0:
                continue
            dy = np.float32(y) - py
            row_b = -cb * dy
            row_power = half_c * dy * dy
            if span_test:
                disc = row_b * row_b - np.float32(4.0) * half_a * (row_power - reach)
                if disc < 0.0:
                    continue
                root = math.sqrt(disc)
                # inv_2a < 0, so (-row_b + root) * inv_2a is the left end.
                left = (root - row_b) * inv_2a - dx0 - np.float32(0.01)
                right = (-root - row_b) * inv_2a - dx0 + np.float32(0.01)
                if left > TILE - 1 or right < 0.0:
                    continue
                lo = max(lane_lo, int(math.floor(left)))
                hi = min(lane_hi, int(math.ceil(right)))
            else:
                lo = lane_lo
                hi = lane_hi
            if lo <= hi and ((1 << (hi + 1)) - (1 << lo)) & ~done[ly] == 0:
                continue
            _row_alpha(alphas, n_rows, dx0, half_a, row_b, row_power, opacity)
            rows[n_rows] = ly
            n_rows += 1
        red = records[g, R_R]
        green = records[g, R_G]
        blue = records[g, R_B]
        z = records[g, R_DEPTH]
        for r in range(n_rows):
            ly = rows[r]
            # Two call sites, each with a constant `labelled`, so neither inlined loop tests
            # it. One loop testing `label_row >= 0` is not always unswitched: on AVX2, LLVM
            # if-converts it into masked loads and stores (vmaskmovps) that run, and cost, on
            # every blend (23-27 % of compositing without labels, on an AMD Zen 2 core).
            if label_row >= 0:
                stopped = _blend_row(acc, ly, alphas, r, True, label_row, red, green, blue, z)
            else:
                stopped = _blend_row(acc, ly, alphas, r, False, 0, red, green, blue, z)
            if stopped:
                done[ly] = _done_pixels(acc, ly)
                open_pixels = np.float32(0.0)
                for i in range(TILE):
                    open_pixels += np.float32(1.0) if acc[ly, ACC_TRANS, i] > np.float32(0.0) else np.float32(0.0)
                alive -= row_alive[ly] - open_pixels
                row_alive[ly] = open_pixels
        if alive <= 0.0:
            break
    for y in range(y_begin, y_end):
        ly = y - y_begin
        label_weights[y, x_begin:x_end, :] = 0.0
        for x in range(x_begin, x_end):
            lx = x - x_begin
            trans = abs(acc[ly, ACC_TRANS, lx])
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


project_gaussians = njit(parallel=True, cache=True)(_project_gaussians)
project_gaussians_serial = njit(cache=True)(_renamed(_project_gaussians, "_serial"))


# ---------------------------------------------------------------------------- culling
# Frustum culling must keep every Gaussian `_project_range` would keep (tile count > 0), so
# that the culled frame is the unculled one bit for bit. `_project_range` keeps Gaussian i
# only if near < tz <= far and its screen square [px - r, px + r] (r = ceil(3 sqrt(lam)),
# lam = mid + sqrt(max(0.1, mid^2 - det)) of the dilated 2D covariance) meets the tile
# grid: px + r >= 1 and px - r < 16 tiles_x (the getRect rounding), and likewise in y.
# Bound on r: lam <= |J|^2 s^2 + 0.3 + sqrt(0.1), with s the largest scale of the Gaussian
# and |J| <= |J|_F = K / tz, K^2 = fx^2 (1 + lim_x^2) + fy^2 (1 + lim_y^2) (x/z, y/z clamped to
# lim in J); so r tz <= 3 K s + (3 sqrt(0.6163) + 1) tz = 3 K s + 3.3552 tz. Multiplied by
# tz > 0, px + r >= 1 implies the half-space fx tx + (cx - 1 + 3.3552) tz + 3 K s >= 0 in camera
# coordinates, and the other three sides alike. The margins below (3.5 tz, 3.003 K s and
# the tolerances) cover rounding with room to spare.
CULL_DEPTH_PAD = 3.5
CULL_SCALE_PAD = 3.003
CULL_TOL = 1e-7

_DEBRUIJN = 0x03F79D71B4CB0A89
_DEBRUIJN_TABLE = np.zeros(64, np.int64)
for _bit in range(64):
    _DEBRUIJN_TABLE[(((1 << _bit) * _DEBRUIJN) & 0xFFFFFFFFFFFFFFFF) >> 58] = _bit
del _bit


@njit(cache=True)
def cull_frame(r_cw, cam_pos, intrinsics, width, height, near, far, tiles_x, tiles_y,
               block_start, block_members, block_centre, block_half, block_scale, bitmap, cands):
    """Write the Gaussians of the blocks that may be visible to `cands`, ascending; returns
    how many. Block b holds block_members[block_start[b]:block_start[b+1]] (every
    Gaussian whose mean lies in the box block_centre[b] +- block_half[b], and whose largest
    scale is at most block_scale[b]). bitmap: (ceil(N / 64),) uint64, all zero, and left so.
    """
    fx = intrinsics[0]
    fy = intrinsics[1]
    cx = intrinsics[2]
    cy = intrinsics[3]
    lim_x = FOV_CLAMP * 0.5 * width / fx
    lim_y = FOV_CLAMP * 0.5 * height / fy
    k_pad = CULL_SCALE_PAD * math.sqrt(fx * fx * (1.0 + lim_x * lim_x) + fy * fy * (1.0 + lim_y * lim_y))
    # Side half-spaces n . t + k_pad s >= 0 in camera coordinates t, turned into world
    # normals (n_w = R_wc n = R_cw^T n): left, right, top, bottom; row 4 is the view axis.
    sides = np.zeros((5, 3))
    sides[0, 0] = fx
    sides[0, 2] = cx - 1.0 + CULL_DEPTH_PAD
    sides[1, 0] = -fx
    sides[1, 2] = TILE * tiles_x - cx + CULL_DEPTH_PAD
    sides[2, 1] = fy
    sides[2, 2] = cy - 1.0 + CULL_DEPTH_PAD
    sides[3, 1] = -fy
    sides[3, 2] = TILE * tiles_y - cy + CULL_DEPTH_PAD
    sides[4, 2] = 1.0
    planes = np.empty((5, 3))
    for p in range(5):
        for j in range(3):
            planes[p, j] = r_cw[0, j] * sides[p, 0] + r_cw[1, j] * sides[p, 1] + r_cw[2, j] * sides[p, 2]
    n_blocks = block_start.shape[0] - 1
    word_lo = bitmap.shape[0]
    word_hi = 0
    for b in range(n_blocks):
        ox = block_centre[b, 0] - cam_pos[0]
        oy = block_centre[b, 1] - cam_pos[1]
        oz = block_centre[b, 2] - cam_pos[2]
        hx = block_half[b, 0]
        hy = block_half[b, 1]
        hz = block_half[b, 2]
        # Depth range of the box along the view axis.
        zc = planes[4, 0] * ox + planes[4, 1] * oy + planes[4, 2] * oz
        ze = abs(planes[4, 0]) * hx + abs(planes[4, 1]) * hy + abs(planes[4, 2]) * hz
        if zc + ze <= near - CULL_TOL or zc - ze > far + CULL_TOL:
            continue
        pad = k_pad * block_scale[b] + CULL_TOL
        inside = True
        for p in range(4):
            top = (planes[p, 0] * ox + planes[p, 1] * oy + planes[p, 2] * oz
                   + abs(planes[p, 0]) * hx + abs(planes[p, 1]) * hy + abs(planes[p, 2]) * hz)
            if top + pad < 0.0:
                inside = False
                break
        if not inside:
            continue
        for m in range(block_start[b], block_start[b + 1]):
            g = block_members[m]
            w = g >> 6
            bitmap[w] |= np.uint64(1) << np.uint64(g & 63)
            word_lo = min(word_lo, w)
            word_hi = max(word_hi, w)
    n = 0
    for w in range(word_lo, word_hi + 1):
        word = bitmap[w]
        if word == 0:
            continue
        bitmap[w] = 0
        base = w * 64
        while word != 0:
            low = word & (~word + np.uint64(1))
            cands[n] = base + _DEBRUIJN_TABLE[(low * np.uint64(_DEBRUIJN)) >> np.uint64(58)]
            n += 1
            word ^= low
    return n


# ---------------------------------------------------------------------------- batches
@njit(cache=True)
def _render_frame(cull, r_cw, cam_pos, intrinsics, width, height, near, far, tiles_x, tiles_y,
                  means, cov3d, opacity, power_min, colors, sh, sh_degree, labels, all_ids,
                  block_start, block_members, block_centre, block_half, block_scale,
                  background, bitmap, cands, records, depth, depth_bits, rects, tile_counts,
                  visible, sort_scratch, histogram, tile_offsets, tile_cursor, tile_ids,
                  acc, row_alive, used, rgb, depth_out, alpha, label_weights, stats):
    """One whole frame on the calling thread: cull, project, bin, composite every tile.
    stats = (candidates projected, visible, tile entries). A frame with more tile entries
    than `tile_ids` holds uses a temporary list (the caller grows its scratch from stats)."""
    if cull:
        n_cand = cull_frame(r_cw, cam_pos, intrinsics, width, height, near, far, tiles_x,
                            tiles_y, block_start, block_members, block_centre, block_half,
                            block_scale, bitmap, cands)
        ids = cands
    else:
        n_cand = all_ids.shape[0]
        ids = all_ids
    entries = _project_range(ids, 0, n_cand, means, cov3d, opacity, power_min, colors, sh,
                             sh_degree, labels, r_cw, cam_pos, intrinsics, width, height, near,
                             far, tiles_x, tiles_y, records, depth, rects, tile_counts)
    if entries > tile_ids.shape[0]:
        tile_ids = np.empty(entries, np.int32)
    n_visible = bin_gaussians(tile_counts, rects, depth_bits, n_cand, tiles_x, visible,
                              sort_scratch, histogram, tile_offsets, tile_cursor, tile_ids)
    for t in range(tile_offsets.shape[0] - 1):
        _composite_tile(t, acc, row_alive, used, records, tile_offsets, tile_ids, tiles_x,
                        background, rgb, depth_out, alpha, label_weights)
    stats[0] = n_cand
    stats[1] = n_visible
    stats[2] = entries


def _render_frames(cull, r_cw, cam_pos, intrinsics, width, height, near, far, tiles_x, tiles_y,
                   means, cov3d, opacity, power_min, colors, sh, sh_degree, labels, all_ids,
                   block_start, block_members, block_centre, block_half, block_scale,
                   background, bitmap, cands, records, depth, depth_bits, rects, tile_counts,
                   visible, sort_scratch, histogram, tile_offsets, tile_cursor, tile_ids,
                   acc, row_alive, used, rgb, depth_out, alpha, label_weights, stats):
    """Frames b = 0..B-1 of cameras (r_cw[b], cam_pos[b]) into rgb[b], depth_out[b], alpha[b],
    label_weights[b], stats[b]. Every scratch array has a leading slot axis (S slots); slot s
    renders frames s, s + S, s + 2S, ... serially, the slots in parallel (one per thread:
    call with S = the numba thread count). Each frame is what `_render_frame` gives alone."""
    n_slots = bitmap.shape[0]
    n_frames = r_cw.shape[0]
    for s in prange(n_slots):
        for b in range(s, n_frames, n_slots):
            _render_frame(cull, r_cw[b], cam_pos[b], intrinsics, width, height, near, far,
                          tiles_x, tiles_y, means, cov3d, opacity, power_min, colors, sh,
                          sh_degree, labels, all_ids, block_start, block_members, block_centre,
                          block_half, block_scale, background, bitmap[s], cands[s], records[s],
                          depth[s], depth_bits[s], rects[s], tile_counts[s], visible[s],
                          sort_scratch[s], histogram[s], tile_offsets[s], tile_cursor[s],
                          tile_ids[s], acc[s], row_alive[s], used[s], rgb[b], depth_out[b],
                          alpha[b], label_weights[b], stats[b])


render_frames = njit(parallel=True, cache=True)(_render_frames)
render_frames_serial = njit(cache=True)(_renamed(_render_frames, "_serial"))
