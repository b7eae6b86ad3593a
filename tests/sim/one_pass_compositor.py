"""The compositor as it was before its two-pass rows (commit 6c790c4): each tile row's alphas and
blend in one loop, the label sum tested inside it. Kept as the reference the two-pass kernel
must match bit for bit (`test_render_kernels.py`): both compile here, on the same CPU, so the
comparison holds on any machine, whatever LLVM makes of either loop.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from singer.sim._render_kernels import (ACC_B, ACC_DEPTH, ACC_G, ACC_LABELS, ACC_R, ACC_TRANS, ALPHA_MAX, ALPHA_MIN,
                                        FASTMATH, R_B, R_CA, R_CB, R_CC, R_DEPTH, R_EX, R_EY, R_G, R_LABEL,
                                        R_OPACITY, R_POWER_MIN, R_PX, R_PY, R_R, SKIP_SPAN_TEST_INSIDE, TILE,
                                        TRANSMITTANCE_MIN, _exp_nonpositive)


@njit(fastmath=FASTMATH, inline="always")
def _one_pass_row(acc, ly, label_row, dx0, half_a, row_b, row_power, opacity, cr, cg, cb, z):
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
        trans = acc[ly, ACC_TRANS, i]  # negative once the pixel is done (see ACC_TRANS)
        ok = (power <= np.float32(0.0)) & (a >= np.float32(ALPHA_MIN)) & (trans > np.float32(0.0))
        next_trans = trans - trans * a
        stop = ok & (next_trans < np.float32(TRANSMITTANCE_MIN))
        add = ok & (next_trans >= np.float32(TRANSMITTANCE_MIN))
        w = a * trans if add else np.float32(0.0)
        acc[ly, ACC_TRANS, i] = next_trans if add else (-trans if stop else trans)
        acc[ly, ACC_R, i] += w * cr
        acc[ly, ACC_G, i] += w * cg
        acc[ly, ACC_B, i] += w * cb
        acc[ly, ACC_DEPTH, i] += w * z
        if label_row >= 0:  # loop-invariant: LLVM unswitches it, the label-free loop does less
            acc[ly, label_row, i] += w
        finished += np.float32(1.0) if stop else np.float32(0.0)
    return finished


@njit(fastmath=FASTMATH)
def _one_pass_tile(t, acc, row_alive, used, records, tile_offsets, tile_ids, tiles_x,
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
            finished = _one_pass_row(acc, ly, label_row, dx0, half_a, row_b, row_power,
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


@njit
def one_pass_composite(records, tile_offsets, tile_ids, tile_order, tiles_x, background, rgb, depth, alpha,
                       label_weights, scratch, row_alive_scratch, labels_used_scratch):
    """`composite_tiles_serial`'s signature, over the one-pass tile."""
    for k in range(tile_order.shape[0]):
        _one_pass_tile(tile_order[k], scratch[0], row_alive_scratch[0], labels_used_scratch[0], records,
                       tile_offsets, tile_ids, tiles_x, background, rgb, depth, alpha, label_weights)
