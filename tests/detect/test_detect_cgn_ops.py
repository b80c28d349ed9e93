"""Known-answer tests of the PointNet++ neighbourhood ops and the Contact-GraspNet conventions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nvsgrasp.detect.pointnet2 import ball_query, farthest_point_sample, knn_interpolate


def test_fps_matches_brute_force_and_keeps_selection_order():
    rng = np.random.default_rng(3)
    p = rng.random((500, 3)).astype(np.float32)
    got = farthest_point_sample(p, 40, start=7)
    sel = [7]
    d = ((p - p[7]) ** 2).sum(1)
    for _ in range(39):
        sel.append(int(np.argmax(d)))
        d = np.minimum(d, ((p - p[sel[-1]]) ** 2).sum(1))
    assert got.tolist() == sel


def test_fps_rejects_bad_start():
    with pytest.raises(ValueError, match="start"):
        farthest_point_sample(np.zeros((5, 3), np.float32), 3, start=9)


def test_ball_query_keeps_first_k_in_index_order_not_nearest():
    # 100 in-ball points whose distance *decreases* with index: the first 64 by index are the farthest.
    n = 100
    r = np.linspace(0.009, 0.001, n)
    src = np.zeros((n + 1, 3), np.float32)
    src[1:, 0] = r
    src[0] = [0.5, 0.5, 0.5]  # point 0 is far away: the self-loop neighbour of centre 0
    ctr = torch.zeros((1, 3))
    bq = ball_query(torch.from_numpy(src), ctr, [0.01], k=64, self_loop=True)
    idx = bq.index[0][0].tolist()
    assert idx[:64] == list(range(1, 65))  # index order
    assert idx[64] == 0  # self-loop quirk: input point i joins centre i's set wherever it is
    assert int(bq.count[0][0]) >= 64
    nearest = ball_query(torch.from_numpy(src), ctr, [0.01], k=64, self_loop=False, order="nearest")
    assert nearest.index[0][0].tolist() == list(range(n, n - 64, -1))


def test_ball_query_is_strict_and_pads_with_the_self_loop():
    src = torch.tensor([[0.0, 0, 0], [0.02, 0, 0], [0.0199, 0, 0], [1.0, 0, 0]])
    bq = ball_query(src, src[:2], [0.02], k=4, self_loop=True)
    # Centre 0: points 0 and 2 are inside (d < r); point 1 sits exactly on the radius and is out.
    assert bq.index[0][0, :2].tolist() == [0, 2]
    assert bq.valid[0][0].tolist() == [True, True, False, False, True]
    assert bq.index[0][0, 2:].tolist() == [0, 0, 0]  # padding = centre 0's self-loop point
    assert bq.index[0][1, 4].item() == 1


def test_knn_interpolate_onto_itself_is_identity():
    rng = np.random.default_rng(0)
    pos = torch.from_numpy(rng.random((50, 3)).astype(np.float32))
    f = torch.from_numpy(rng.normal(size=(50, 8)).astype(np.float32))
    assert torch.allclose(knn_interpolate(f, pos, pos, 3), f, atol=1e-5)


def test_knn_interpolate_inverse_square_weights():
    src = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0], [5.0, 5, 5]])
    f = torch.tensor([[1.0], [2.0], [3.0], [100.0]])
    out = knn_interpolate(f, src, torch.zeros((1, 3)) + torch.tensor([0.5, 0, 0]), 3)
    w = 1 / np.array([0.25, 0.25, 4.25])
    assert out.item() == pytest.approx(float((w * [1, 2, 3]).sum() / w.sum()), rel=1e-5)


def test_blocked_ball_query_equals_brute_force_on_a_multi_block_cloud():
    # 20 k points in random order, with a dense cluster (balls fill in the first block) and a
    # sparse spread (balls need every block): the block walk must give exactly the first 64
    # in-ball indices of a plain scan.
    rng = np.random.default_rng(7)
    dense = rng.normal(scale=0.03, size=(12000, 3))
    sparse = rng.uniform(-0.5, 0.5, size=(8000, 3))
    src = np.concatenate([dense, sparse]).astype(np.float32)[rng.permutation(20000)]
    centres_idx = rng.choice(20000, 300, replace=False)
    radii = (0.02, 0.04, 0.08)
    bq = ball_query(torch.from_numpy(src), torch.from_numpy(src[centres_idx]), radii, k=64, self_loop=False,
                    block=2048)
    for j, r in enumerate(radii):
        for i, ci in enumerate(centres_idx):
            d = src - src[ci]
            inside = np.flatnonzero((d * d).sum(1) < np.float32(r) ** 2)[:64]
            got = bq.index[j][i][bq.valid[j][i]].numpy()
            np.testing.assert_array_equal(got, inside)


@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_ball_query_equals_the_torch_one_bit_for_bit(seed):
    """The CPU kernel and the torch ops (the CUDA path) give the same indices and counts, counts cut at
    the block where a ball filled included: random clouds, k and blocks, with sources on the spheres
    of the radii (the strict r² test decides there) and repeated points."""
    from nvsgrasp.detect.pointnet2 import _first_in_ball_numba, _first_in_ball_torch

    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(300, 9000)), int(rng.integers(20, 400))
    src = (rng.random((n, 3)) * rng.uniform(0.05, 0.4) - 0.1).astype(np.float32)
    centres = src[rng.choice(n, m, replace=False)]
    radii = [0.08, 0.004, 0.02][: int(rng.integers(2, 4))]  # large balls fill, small ones do not
    direction = rng.normal(size=(200, 3))
    on_sphere = centres[rng.integers(0, m, 200)] + (direction / np.linalg.norm(direction, axis=1, keepdims=True)
                                                     * rng.choice(radii, 200)[:, None])
    src = np.concatenate([src, on_sphere.astype(np.float32), src[:50]])[rng.permutation(n + 250)]
    k, block = int(rng.choice([4, 16, 64])), int(rng.choice([64, 500, 2048]))
    a = _first_in_ball_torch(torch.from_numpy(src), torch.from_numpy(centres), radii, k, k + 1, block)
    b = _first_in_ball_numba(torch.from_numpy(src), torch.from_numpy(centres), radii, k, k + 1, block)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert int((a[1] >= k).sum()) > 0 and int((a[1] < k).sum()) > 0  # full and partly filled balls both
