"""Synthetic segmentation data: coloured squares, queried by colour."""

import numpy as np

SQUARE_COLOURS = np.array([[220, 40, 40], [40, 200, 60], [50, 80, 230], [230, 210, 40]], np.uint8)


def coloured_squares(n, height=36, width=64, seed=0, absent_rate=0.25):
    """Frames with 2-3 coloured squares on a noisy grey background; the query is a colour.

    Returns rgb (n, h, w, 3) uint8, query_ids (n,), targets (n, h, w) (1 on the queried
    colour's square), embeds (4, 384) random unit vectors, and a mask of the frames where the
    queried colour is absent and only other squares are in view.
    """
    rng = np.random.default_rng(seed)
    base = rng.integers(90, 140, (n, height, width, 1)) + rng.integers(-10, 10, (n, height, width, 3))
    rgb = base.clip(0, 255).astype(np.uint8)
    query_ids = rng.integers(0, len(SQUARE_COLOURS), n)
    targets = np.zeros((n, height, width), np.float32)
    absent = np.zeros(n, bool)
    for i in range(n):
        present = rng.random() >= absent_rate
        others = [c for c in range(len(SQUARE_COLOURS)) if c != query_ids[i]]
        rng.shuffle(others)
        for colour in ([query_ids[i]] if present else []) + others[:2]:
            side = int(rng.integers(height // 6, height // 3))
            y = int(rng.integers(0, height - side))
            x = int(rng.integers(0, width - side))
            rgb[i, y:y + side, x:x + side] = SQUARE_COLOURS[colour]
            if colour == query_ids[i]:
                targets[i] = 0.0
                targets[i, y:y + side, x:x + side] = 1.0
            else:
                # A later square may cover part of the target: the target is what is visible.
                targets[i, y:y + side, x:x + side] = 0.0
        absent[i] = not present
    embeds = np.random.default_rng(1).normal(size=(len(SQUARE_COLOURS), 384)).astype(np.float32)
    embeds /= np.linalg.norm(embeds, axis=1, keepdims=True)
    return rgb, query_ids, targets, embeds, absent
