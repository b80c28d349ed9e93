"""PointNet++ neighbourhood ops in numpy, PyTorch and numba (no torch_cluster / torch_geometric).

These reproduce the exact semantics the Contact-GraspNet checkpoint was trained with
(docs/detect.md, contact_graspnet), which differ from "textbook" PointNet++:

* :func:`farthest_point_sample`: greedy FPS from a given start index, centres kept in
  *selection order*, squared Euclidean distances, first maximum wins ties.
* :func:`ball_query`: for each centre, the **first** ``k`` source points with squared distance
  strictly below r², in *source-index order* (torch_cluster's CUDA ``radius``), not the k nearest.
  With ``self_loop=True`` a last column holds source point ``i`` for centre ``i`` (PyG
  ``PointNetConv(add_self_loops=True)`` on a bipartite graph), wherever that point lies.
* :func:`knn_interpolate`: inverse squared-distance weights over the 3 nearest source points,
  ``1 / max(d², 1e-16)``, normalised.

All functions take and return torch tensors on the caller's device, except FPS, which runs in
numpy on the CPU (a Python loop of numpy ops on 20 k points is ~10x faster than the same loop in
torch, because torch's per-op overhead dominates at this size). On a CPU the ball query's walk is
a compiled loop (numba, nvsgrasp/detect/ball_query_numba.py) that gives the torch ops' indices and
counts bit for bit (docs/detect.md); where numba does not load, the torch ops run, as the splat
falls back to the torch rasterizer.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

__all__ = ["BallQuery", "ball_query", "farthest_point_sample", "knn_interpolate", "squared_distances"]


def farthest_point_sample(points: np.ndarray | torch.Tensor, num: int, start: int = 0) -> np.ndarray:
    """Indices of ``num`` farthest-point samples of ``points`` (N, 3), in selection order.

    The first index is ``start``; each next one maximises the squared distance to the already
    selected set (the first maximum in index order wins ties, like torch_cluster's ``fps``).
    If ``num >= N`` all N indices are returned in FPS order.

    Returns:
        (min(num, N),) int64 indices into ``points``.
    """
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    p = np.ascontiguousarray(points, dtype=np.float32)
    n = p.shape[0]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected (N, 3), got shape {p.shape}")
    if not 0 <= start < max(n, 1):
        raise ValueError(f"start: expected an index in [0, {n}), got {start}")
    num = min(int(num), n)
    x, y, z = p[:, 0].copy(), p[:, 1].copy(), p[:, 2].copy()
    out = np.empty(num, dtype=np.int64)
    dist = np.full(n, np.inf, dtype=np.float32)
    tmp = np.empty(n, dtype=np.float32)
    acc = np.empty(n, dtype=np.float32)
    last = int(start)
    for i in range(num):
        out[i] = last
        # (dx² + dy²) + dz², in float32, the same summation order as torch's sum over xyz.
        np.subtract(x, x[last], out=tmp)
        np.multiply(tmp, tmp, out=acc)
        np.subtract(y, y[last], out=tmp)
        tmp *= tmp
        acc += tmp
        np.subtract(z, z[last], out=tmp)
        tmp *= tmp
        acc += tmp
        np.minimum(dist, acc, out=dist)
        last = int(dist.argmax())
    return out


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(A, B) squared distances by ‖a‖² + ‖b‖² − 2 a·b (fast, ~1e-7 absolute error for |x| < 1 m)."""
    d = (a * a).sum(1, keepdim=True) + (b * b).sum(1)[None, :]
    d.addmm_(a, b.T, alpha=-2.0)
    return d.clamp_min_(0.0)


class BallQuery:
    """Neighbour indices of one centre set for several radii (see :func:`ball_query`).

    Attributes:
        index: list, per radius, of (M, k + self_loop) int64 source indices. Slots beyond the
            in-ball count are padded with the centre's self-loop point (``i``) if ``self_loop``
            is set, else with the first neighbour; duplicates do not change a max-pool.
        valid: list, per radius, of (M, k + self_loop) bool; False marks padded slots.
        count: list, per radius, of (M,) int64 in-ball counts; with ``order="index"`` the search
            stops early, so a count >= ``k`` only means "at least k".
    """

    def __init__(self, index: list[torch.Tensor], valid: list[torch.Tensor], count: list[torch.Tensor]):
        self.index, self.valid, self.count = index, valid, count


def ball_query(
    src: torch.Tensor,
    centres: torch.Tensor,
    radii: list[float] | tuple[float, ...],
    k: int = 64,
    self_loop: bool = True,
    order: str = "index",
    chunk: int = 256,
    block: int = 2048,
) -> BallQuery:
    """Radius neighbourhoods of ``centres`` (M, 3) among ``src`` (N, 3), for every radius at once.

    Args:
        src: (N, 3) float32 source points.
        centres: (M, 3) float32 centre points (M <= N when ``self_loop``).
        radii: radii in metres; a source point is in the ball iff its squared distance < r².
        k: maximum number of in-ball neighbours kept per centre (64 in the checkpoint).
        self_loop: append source point ``i`` as an extra neighbour of centre ``i`` (PyG quirk).
        order: ``index`` keeps the first ``k`` in-ball points in source-index order (what the
            weights were trained with); ``nearest`` keeps the ``k`` nearest (only for tests that
            show the difference matters).
        chunk: centres per distance block of the ``nearest`` variant (memory: chunk × N floats).
        block: sources per distance block of the ``index`` rule (memory: M × block floats).

    Returns:
        :class:`BallQuery` with one entry per radius, in the order given.
    """
    if order not in ("index", "nearest"):
        raise ValueError(f"order: expected 'index' or 'nearest', got {order!r}")
    m, n = centres.shape[0], src.shape[0]
    if self_loop and m > n:
        raise ValueError(f"self_loop needs at most as many centres as sources, got {m} > {n}")
    if order == "nearest":
        return _ball_query_nearest(src, centres, radii, k, self_loop, chunk)
    compiled = src.device.type == "cpu" and src.dtype == centres.dtype == torch.float32 and _kernel() is not None
    first = _first_in_ball_numba if compiled else _first_in_ball_torch
    idx, count = first(src, centres, radii, k, k + (1 if self_loop else 0), block)
    ar = torch.arange(m, device=src.device)
    index, valid, counts = [], [], []
    for j in range(len(radii)):
        val = idx[j] >= 0
        pad = ar if self_loop else torch.where(val[:, 0], idx[j, :, 0], torch.zeros_like(ar))
        out = torch.where(val, idx[j], pad[:, None])
        if self_loop:
            out[:, k] = ar
            val[:, k] = True
        index.append(out)
        valid.append(val)
        counts.append(count[j])
    return BallQuery(index, valid, counts)


def _first_in_ball_torch(src, centres, radii, k: int, width: int, block: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`ball_query`'s ``index`` rule in torch ops (any device): (R, M, width) int64 indices of
    each centre's first ``k`` in-ball sources per radius (-1 beyond them) and (R, M) in-ball counts."""
    m, n = centres.shape[0], src.shape[0]
    dev = src.device
    R = len(radii)
    idx = torch.full((R, m, width), -1, dtype=torch.long, device=dev)
    count = torch.zeros((R, m), dtype=torch.long, device=dev)
    r2 = [float(r) ** 2 for r in radii]
    r_t = torch.tensor([float(r) for r in radii], device=dev)
    full = torch.zeros((R, m), dtype=torch.bool, device=dev)
    # Walk the sources in index order, block by block; a centre leaves a radius once it has that
    # radius' first k points, and leaves the walk when all its radii are full (dense balls finish
    # after a block or two; the candidate radius shrinks as the large balls fill up).
    for start in range(0, n, block):
        todo = ~full
        live = todo.any(0)
        if not bool(live.any()):
            break
        active = torch.nonzero(live, as_tuple=True)[0]
        blk = src[start : start + block]
        c = centres[active]
        # Candidates by the fast matmul distance with a small margin; membership is then decided
        # on the exact float32 squared difference, like torch_cluster's kernel computes it.
        # Per centre, the largest radius that still needs points; |c - p|² < r² is tested as
        # |p|² - 2 c·p < r² - |c|² (one matmul with the |p|² row as its bias, no clamp).
        r_open = (todo[:, active].float() * (r_t[:, None] + 1e-4)).amax(0) ** 2
        lhs = torch.addmm((blk * blk).sum(1)[None, :], c, blk.T, alpha=-2.0)
        rr, cc = torch.nonzero(lhs < (r_open - (c * c).sum(1))[:, None], as_tuple=True)  # row-major
        diff = blk[cc] - c[rr]
        d2 = (diff * diff).sum(1)
        for j in range(R):
            g_all = active[rr]
            sel = (d2 < r2[j]) & todo[j, g_all]
            rj, cj, g = rr[sel], cc[sel], g_all[sel]
            rank = torch.arange(len(rj), device=dev) - torch.searchsorted(rj, rj) + count[j, g]
            keep = rank < k
            idx[j, g[keep], rank[keep]] = cj[keep] + start
            count[j] += torch.bincount(g, minlength=m)
        full = count >= k
    return idx, count


@functools.cache
def _kernel():
    """The compiled walk (``ball_query_numba.first_in_ball``), or None where numba does not load."""
    try:
        from nvsgrasp.detect.ball_query_numba import first_in_ball
    except Exception:  # noqa: BLE001 - a missing or binary-incompatible numba/llvmlite fails in several ways
        return None
    return first_in_ball


def _first_in_ball_numba(src, centres, radii, k: int, width: int, block: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_first_in_ball_torch` compiled for float32 CPU tensors (:func:`_kernel`):
    the same indices and counts, bit for bit (tests/detect/test_detect_cgn_ops.py), without the torch
    ops' per-op overhead (docs/detect.md)."""
    R, m = len(radii), centres.shape[0]
    idx = np.full((R, m, width), -1, np.int64)
    count = np.zeros((R, m), np.int64)
    # r² in double, then float32: what the comparison of a float32 tensor with a Python float does.
    r2 = np.array([float(r) ** 2 for r in radii], np.float32)
    xyz = np.ascontiguousarray(src.detach().numpy().T, np.float32)
    c = np.ascontiguousarray(centres.detach().numpy(), np.float32)
    _kernel()(xyz, c, r2, k, block, idx, count)
    return torch.from_numpy(idx), torch.from_numpy(count)


def _ball_query_nearest(src, centres, radii, k, self_loop, chunk) -> BallQuery:
    """The k *nearest* in-ball points (not what the weights expect; for tests of that)."""
    m = centres.shape[0]
    dev = src.device
    rows_l, cols_l, d2_l = [], [], []
    r_cand = (float(max(radii)) + 1e-4) ** 2
    for s in range(0, m, chunk):
        c = centres[s : s + chunk]
        rr, cc = torch.nonzero(squared_distances(c, src) < r_cand, as_tuple=True)
        diff = src[cc] - c[rr]
        rows_l.append(rr + s)
        cols_l.append(cc)
        d2_l.append((diff * diff).sum(1))
    rows, cols, d2 = torch.cat(rows_l), torch.cat(cols_l), torch.cat(d2_l)
    ar = torch.arange(m, device=dev)
    width = k + (1 if self_loop else 0)
    index, valid, count = [], [], []
    for r in radii:
        sel = d2 < r * r
        rr, cc, dd = rows[sel], cols[sel], d2[sel]
        o = torch.argsort(dd, stable=True)
        rr, cc = rr[o], cc[o]
        o = torch.argsort(rr, stable=True)
        rr, cc = rr[o], cc[o]
        rank = torch.arange(len(rr), device=dev) - torch.searchsorted(rr, rr)
        keep = rank < k
        idx = torch.full((m, width), -1, dtype=torch.long, device=dev)
        idx[rr[keep], rank[keep]] = cc[keep]
        val = idx >= 0
        pad = ar if self_loop else torch.where(val[:, 0], idx[:, 0], torch.zeros_like(ar))
        idx = torch.where(val, idx, pad[:, None])
        if self_loop:
            idx[:, k] = ar
            val[:, k] = True
        index.append(idx)
        valid.append(val)
        count.append(torch.bincount(rr, minlength=m))
    return BallQuery(index, valid, count)


def knn_interpolate(
    feat_src: torch.Tensor, pos_src: torch.Tensor, pos_dst: torch.Tensor, k: int = 3
) -> torch.Tensor:
    """Features at ``pos_dst`` (T, 3) interpolated from ``feat_src`` (S, C) at ``pos_src`` (S, 3).

    Weights are 1 / max(d², 1e-16) over the ``k`` nearest sources (exact float32 d²), normalised.

    Returns:
        (T, C) interpolated features.
    """
    k = min(k, pos_src.shape[0])
    approx = squared_distances(pos_dst, pos_src)
    nn_idx = torch.topk(approx, k, dim=1, largest=False).indices  # (T, k)
    diff = pos_src[nn_idx] - pos_dst[:, None, :]
    d2 = (diff * diff).sum(-1)
    w = 1.0 / d2.clamp_min(1e-16)
    w = w / w.sum(1, keepdim=True)
    return (feat_src[nn_idx] * w[..., None]).sum(1)
