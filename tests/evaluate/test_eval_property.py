"""Property: on random grasps around random boxes, ray-cast force closure equals an exact box computation.

Compared are the grasps whose contacts lie farther than 3 mm from every box edge (and whose
outcome does not hinge on a hair: a jaw ray within 10 µm of the box, or an angle within 1e-6 of a
friction-cone boundary, is skipped).
"""

from __future__ import annotations

import math

import numpy as np
from eval_helpers import box, grasps
from scipy.spatial.transform import Rotation

from nvsgrasp.config import EvaluateConfig
from nvsgrasp.evaluate import evaluate_grasps

MU = EvaluateConfig().friction_coefficients
EDGE = 0.003


def first_hit(o, d, half_ext, reach):
    """Exact first surface point of the segment o + s d, s in [0, reach], on the box |x_k| <= e_k.

    Returns (found, s, axis of the face) per row.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half_ext - o) / d
        t2 = (half_ext - o) / d
    lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
    tmin, tmax = lo.max(axis=1), hi.min(axis=1)
    meets = tmin <= tmax
    entry = meets & (tmin >= 0)  # starts outside: enters
    exit_ = meets & (tmin < 0) & (tmax >= 0)  # starts inside: leaves
    s = np.where(entry, tmin, np.where(exit_, tmax, np.inf))
    axis = np.where(entry, lo.argmax(axis=1), hi.argmin(axis=1))
    return (entry | exit_) & (s <= reach), s, axis


def test_ray_cast_fc_equals_exact_box_fc():
    rng = np.random.default_rng(11)
    objects, rows = [], []
    n_per = 300
    for k in range(4):
        ext = rng.uniform(0.02, 0.09, 3)
        Rb = Rotation.random(random_state=100 + k).as_matrix()
        cb = np.array([0.6 * k - 0.9, 0.0, 0.3])  # far apart: no jaw reaches another box
        objects.append(box(object_id=k, extents=ext, center=cb, R=Rb))
        R = Rotation.random(n_per, random_state=200 + k).as_matrix()
        t = cb + rng.uniform(-0.05, 0.05, (n_per, 3))
        # Aim about half of the closing lines close to the box centre so that many grasps are FC.
        aim = rng.random(n_per) < 0.5
        a = R[:, :, 0]
        d = rng.uniform(0.005, 0.04, n_per)
        t[aim] = cb + rng.normal(scale=0.003, size=(aim.sum(), 3)) - d[aim, None] * a[aim]
        rows.append((R, t, rng.uniform(0.01, 0.1, n_per), d, ext, Rb, cb))
    R = np.concatenate([r[0] for r in rows])
    t = np.concatenate([r[1] for r in rows])
    w = np.concatenate([r[2] for r in rows])
    dep = np.concatenate([r[3] for r in rows])
    g = grasps(R, t, width=w, depth=dep)
    tab = evaluate_grasps(g, objects, EvaluateConfig(check_collision=False)).table

    compared = fc_seen = nfc_seen = 0
    for k, (Rk, tk, wk, dk, ext, Rb, cb) in enumerate(rows):
        sl = slice(k * n_per, (k + 1) * n_per)
        c = (tk + dk[:, None] * Rk[:, :, 0] - cb) @ Rb  # tip centres in the box frame
        a = Rk[:, :, 1] @ Rb
        half, e = wk / 2, ext / 2
        jaws = []
        for sign in (1.0, -1.0):
            o, dirn = c - sign * half[:, None] * a, sign * a
            found, s, axis = first_hit(o, dirn, e, half)
            grow, _, _ = first_hit(o, dirn, e + 1e-5, half + 1e-5)
            shrink, _, _ = first_hit(o, dirn, e - 1e-5, half - 1e-5)
            p = o + np.where(found, s, 0.0)[:, None] * dirn
            margin = np.where(found, np.min(np.where(np.eye(3, dtype=bool)[axis], np.inf, e - np.abs(p)), axis=1), np.inf)
            stable = (grow == shrink) & (margin > EDGE)
            jaws.append((found, p, axis, stable))
        (f1, p1, ax1, st1), (f2, p2, ax2, st2) = jaws
        both = f1 & f2
        v = p2 - p1
        lv = np.linalg.norm(v, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            alpha = np.maximum(np.arccos(np.abs(v[np.arange(len(v)), ax1]) / lv),
                               np.arccos(np.abs(v[np.arange(len(v)), ax2]) / lv))
        ok_mu = both & (lv > 0)
        exact_fc = ok_mu & (alpha <= math.atan(max(MU)))
        exact_min = np.full(len(v), np.nan)
        for m in sorted(MU, reverse=True):
            exact_min[ok_mu & (alpha <= math.atan(m))] = m
        far_from_boundary = ~ok_mu | (np.min(np.abs(alpha[:, None] - np.arctan(MU)[None]), axis=1) > 1e-6)
        use = st1 & st2 & far_from_boundary
        got = tab.iloc[sl]
        np.testing.assert_array_equal(got.fc.to_numpy()[use], exact_fc[use])
        np.testing.assert_array_equal(got.contacts_found.to_numpy()[use], both[use])
        np.testing.assert_allclose(got.min_mu.to_numpy()[use], exact_min[use])
        world_p1 = p1 @ Rb.T + cb
        sel = use & both
        np.testing.assert_allclose(got[["contact1_x", "contact1_y", "contact1_z"]].to_numpy()[sel], world_p1[sel],
                                   atol=2e-6)
        # Normals: the hit face's axis, pointing against jaw 1's travel (+closing), in the scene frame.
        n1 = got[["normal1_x", "normal1_y", "normal1_z"]].to_numpy()[sel]
        face_axis = Rb[:, ax1[sel]].T  # box axis of each hit face, scene frame
        np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", n1, face_axis)), 1.0, atol=1e-5)
        assert np.all(np.einsum("ij,ij->i", n1, Rk[sel, :, 1]) <= 1e-9)
        compared += use.sum()
        fc_seen += (use & exact_fc).sum()
        nfc_seen += (use & ~exact_fc & both).sum()
    assert compared > 0.7 * len(g)
    assert fc_seen > 50 and nfc_seen > 50  # both outcomes are exercised with contacts on both jaws
