"""The ball query's walk compiled for the CPU (numba): :func:`nvsgrasp.detect.pointnet2.ball_query`
calls it on float32 CPU tensors and falls back to its torch ops where this module does not import
(docs/detect.md, contact_graspnet)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def first_in_ball(xyz, centres, r2, k, block, idx, count):  # pragma: no cover (compiled)
    """Per centre, walk the sources ``xyz`` (3, N) in index order, ``block`` at a time: the squared
    distance ``(dx² + dy²) + dz²`` in float32 (torch's order over xyz, no fused multiply-add), then per
    radius still open the in-ball sources, the first ``k`` into ``idx`` (R, M, ≥ k) and all of them
    counted in ``count`` (R, M); a radius closes after the block in which its count reached ``k``
    and the centre's walk ends when every radius is closed, as in :func:`nvsgrasp.detect.pointnet2._first_in_ball_torch`."""
    n, m, R = xyz.shape[1], centres.shape[0], r2.shape[0]
    xs, ys, zs = xyz[0], xyz[1], xyz[2]
    closed = np.zeros(R, np.bool_)
    d2 = np.empty(block, np.float32)
    for i in range(m):
        cx, cy, cz = centres[i, 0], centres[i, 1], centres[i, 2]
        closed[:] = False
        n_closed = 0
        for start in range(0, n, block):
            stop = min(start + block, n)
            for p in range(start, stop):
                dx = xs[p] - cx
                dy = ys[p] - cy
                dz = zs[p] - cz
                d2[p - start] = (dx * dx + dy * dy) + dz * dz
            for j in range(R):
                if closed[j]:
                    continue
                rj, c = r2[j], count[j, i]
                for q in range(stop - start):
                    if d2[q] < rj:
                        if c < k:
                            idx[j, i, c] = start + q
                        c += 1
                count[j, i] = c
                if c >= k:
                    closed[j] = True
                    n_closed += 1
            if n_closed == R:
                break
