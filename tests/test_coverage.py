"""Coverage-driven novel views (nvsgrasp.coverage) on an analytic scene whose answer is known.

The scene is one axis-aligned box standing on the table plane z = 0, ray-cast exactly in numpy:
face A is the box's +x side, face B its +y side (larger than the others), face C its -x side. Box
faces lie half way between voxel planes, so a face re-seen from another viewpoint lands in the same
voxels. Cameras look horizontally-ish at the box from 0.4 m, below its top face.
"""

from __future__ import annotations

import numpy as np
import pytest

from nvsgrasp.config import ViewsConfig
from nvsgrasp.coverage import CoverageChoice, choose_coverage, surface_voxels
from nvsgrasp.geometry import look_at
from nvsgrasp.views import (
    coverage_views,
    eligible_novel_view_ids,
    real_view_ids,
    real_views,
    select_views,
    synthesized_candidate_poses,
    synthesized_poses,
)

# Box: faces at +-0.0725 (x), +-0.0475 (y), 0.0975 (top): mid-voxel for 5 mm voxels.
BOX_LO = np.array([-0.0725, -0.0475, 0.0])
BOX_HI = np.array([0.0725, 0.0475, 0.0975])
TARGET = np.array([0.0, 0.0, 0.04])


class BoxScene:
    """A :class:`~nvsgrasp.coverage.DepthRenderer` ray-casting boxes on a table plane exactly."""

    def __init__(self, boxes=((BOX_LO, BOX_HI),), table_z: float = 0.0, width: int = 96, height: int = 80,
                 f: float = 200.0) -> None:
        self.boxes = [(np.asarray(lo, float), np.asarray(hi, float)) for lo, hi in boxes]
        self.table_z = table_z
        self.width, self.height = width, height
        self.K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
        self.calls: list[int] = []

    def __call__(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.calls.append(len(poses))
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        # Rays with unit z in the camera frame: the ray parameter is the depth along the optical axis.
        d_cam = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                          np.ones_like(u)], -1).reshape(-1, 3)
        out = np.zeros((len(poses), self.height * self.width), dtype=np.float32)
        for i, T in enumerate(np.asarray(poses)):
            o, d = T[:3, 3], d_cam @ T[:3, :3].T
            t = np.full(len(d), np.inf)
            with np.errstate(divide="ignore", invalid="ignore"):
                tp = (self.table_z - o[2]) / d[:, 2]
                t = np.where((tp > 0) & np.isfinite(tp), tp, t)
                for lo, hi in self.boxes:
                    t1, t2 = (lo - o) / d, (hi - o) / d
                    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
                    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
                    hit = (tmax >= tmin) & (tmin > 0)
                    t = np.where(hit & (tmin < t), tmin, t)
            out[i] = np.where(np.isfinite(t), t, 0.0)
        depth = out.reshape(len(poses), self.height, self.width)
        return depth, depth > 0


def cam(azimuth_deg: float, r: float = 0.4, height: float = 0.08, target=TARGET) -> np.ndarray:
    """A camera at ``azimuth_deg`` about the vertical through the box, ``r`` from it, looking at ``target``."""
    a = np.radians(azimuth_deg)
    return look_at([r * np.cos(a), r * np.sin(a), height], target)


CFG = ViewsConfig()  # 5 mm voxels, 60 deg incidence, 5 mm above the table
SCENE = BoxScene()
REAL = cam(0)[None]  # faces A (+x) squarely
# 0, 4: re-see A from nearby; 1 (80 deg) and 2 (90 deg): see B; 3: sees C (-x).
CANDIDATES = np.stack([cam(10), cam(80), cam(90), cam(180), cam(-5)])


def voxels(T: np.ndarray, scene: BoxScene = SCENE, cfg: ViewsConfig = CFG) -> np.ndarray:
    depth, valid = scene(T[None])
    return surface_voxels(depth[0], valid[0], scene.K, T, cfg)


def face_voxel_count(axis: int) -> int:
    """Voxels of one box side face with its normal along ``axis`` (0: faces A, C; 1: face B), above
    the height threshold."""
    other = 1 - axis
    n_other = len(range(int(np.floor(BOX_LO[other] / 0.005)), int(np.floor(BOX_HI[other] / 0.005)) + 1))
    n_z = len(range(int(np.floor(0.005 / 0.005)), int(np.floor(BOX_HI[2] / 0.005)) + 1))
    return n_other * n_z


def test_a_view_shows_the_face_it_faces_and_nothing_else():
    a = voxels(REAL[0])
    # Face A: the whole face (20 x 19 voxels), and not the table.
    assert len(a) == face_voxel_count(0) == 380
    assert not np.intersect1d(a, voxels(cam(180))).size  # face C: disjoint voxels


def test_unseen_face_first_then_the_next_unseen_face():
    choice = choose_coverage(CANDIDATES, REAL, SCENE, 3, CFG)
    assert isinstance(choice, CoverageChoice)
    # (a) a view of face B (the largest unseen face) before any view re-seeing face A.
    assert choice.order[0] in (1, 2)
    assert choice.gains[0] >= 0.9 * face_voxel_count(1)
    # (b) then face C, although the other view of B comes earlier in the candidate list.
    assert choice.order[1] == 3
    assert choice.gains[1] >= 0.9 * face_voxel_count(0)
    # Everything left re-sees a shown face: at most a few voxels each (the other B view, A views).
    assert choice.gains[2] <= 0.05 * choice.gains[0]
    assert np.all(np.diff(choice.gains) <= 0)
    assert choice.seen_real == len(voxels(REAL[0]))
    assert choice.seen_total == choice.seen_real + choice.gains.sum()
    np.testing.assert_array_equal(choice.candidate_voxels, [len(voxels(T)) for T in CANDIDATES])


def test_edge_on_surface_adds_nothing():
    # (c) At 15 deg azimuth face B is seen at ~75 deg incidence (> 60): not shown; face A is re-seen.
    # (A few voxels of B next to the A/B edge remain, where the normal estimate blends the faces.)
    T = cam(15)
    steep = CFG.model_copy(update={"coverage_max_incidence_deg": 85.0})
    assert np.setdiff1d(voxels(T), voxels(REAL[0])).size <= 5
    assert np.setdiff1d(voxels(T, cfg=steep), voxels(REAL[0], cfg=steep)).size > 0.3 * face_voxel_count(1)
    choice = choose_coverage(np.stack([T, cam(100)]), REAL, SCENE, 2, CFG)
    assert list(choice.order) == [1, 0] and choice.gains[1] <= 5


def test_table_does_not_count():
    # (d) A view of bare table (looking down beside the box) shows nothing; raise the same plane to
    # 2 cm and it does, so the height threshold is what removes it.
    T = look_at([0.6, 0.6, 0.3], [0.45, 0.45, 0.0])
    table = BoxScene(boxes=())
    assert voxels(T, scene=table).size == 0
    assert voxels(T, scene=BoxScene(boxes=(), table_z=0.02)).size > 100
    # The box view keeps its faces but none of the table it also sees.
    depth, valid = SCENE(REAL)
    assert (depth[0][valid[0]] > 0.45).any()  # the table is in the image
    assert len(voxels(REAL[0])) == face_voxel_count(0)
    choice = choose_coverage(np.stack([T, cam(90)]), REAL, SCENE, 2, CFG)
    assert list(choice.order) == [1, 0] and choice.gains[1] == 0


def test_deterministic_nested_and_batched():
    # (e) Same inputs, same choice; n = 2 is a prefix of n = 4; batch size changes nothing.
    scene = BoxScene()
    two = choose_coverage(CANDIDATES, REAL, scene, 2, CFG)
    four = choose_coverage(CANDIDATES, REAL, scene, 4, CFG, batch=2)
    assert scene.calls[-3:] == [2, 2, 1]  # candidates rendered 2 at a time
    again = choose_coverage(CANDIDATES, REAL, scene, 4, CFG)
    np.testing.assert_array_equal(four.order, again.order)
    np.testing.assert_array_equal(four.gains, again.gains)
    np.testing.assert_array_equal(two.order, four.order[:2])
    np.testing.assert_array_equal(two.gains, four.gains[:2])
    # More views asked for than candidates: all of them, each once; gains 0 picked by lowest index.
    all_ = choose_coverage(CANDIDATES, REAL, scene, 10, CFG)
    assert sorted(all_.order) == list(range(len(CANDIDATES)))
    dup = choose_coverage(np.stack([cam(90), cam(0), cam(0), cam(90)]), REAL, scene, 4, CFG)
    assert list(dup.order) == [0, 1, 2, 3] and list(dup.gains[1:]) == [0, 0, 0]


def test_renderer_shape_is_checked():
    class Lying:  # claims 10 rows, renders 80
        K, width, height = SCENE.K, SCENE.width, 10

        def __call__(self, poses):
            return SCENE(poses)

    bad = Lying()
    with pytest.raises(ValueError, match=r"depth renderer: expected .*\(1, 10, 96\)"):
        choose_coverage(CANDIDATES, REAL, bad, 1, CFG)


def dataset_poses() -> np.ndarray:
    """Dataset views: 0 real (faces A), then the candidates (ids 1..5), then 6 looking away from the box."""
    away = look_at([0.4, 0.0, 0.08], [0.8, 0.3, 0.08])
    return np.concatenate([REAL, CANDIDATES, away[None]])


def test_select_views_coverage_dataset_candidates():
    poses = dataset_poses()
    cfg = ViewsConfig(num_real=1, real_center=0, num_novel=2, novel_strategy="coverage", novel_max_angle_deg=179)
    df = select_views(poses, cfg, depth_renderer=SCENE)
    assert list(df.columns) == ["view_id", "kind", "pose", "has_gt", "source"]
    assert df.iloc[:1].equals(real_views(poses, cfg))
    novel = df[df.kind == "novel"]
    assert novel.view_id.iloc[0] in (2, 3) and novel.view_id.iloc[1] == 4  # dataset ids = candidates + 1
    assert novel.has_gt.all() and (novel.source == "dataset").all()
    rows, choice = coverage_views(poses, cfg, SCENE)
    assert rows.reset_index(drop=True).equals(novel.reset_index(drop=True))
    assert list(eligible_novel_view_ids(poses, real_view_ids(len(poses), cfg), cfg)[choice.order]) == list(
        novel.view_id
    )
    # Candidates are the eligible views only: with a 30 deg limit, the views of B and C drop out.
    narrow = cfg.model_copy(update={"novel_max_angle_deg": 30})
    assert set(select_views(poses, narrow, depth_renderer=SCENE).view_id[1:]) == {1, 5}


def test_select_views_coverage_synthesized_candidates():
    # Two real views either side of face A (their axes meet at the box, the candidates' look-at point).
    poses = np.concatenate([np.stack([cam(-3), cam(3)]), CANDIDATES])
    cfg = ViewsConfig(num_real=2, real_center=0, real_spacing=1, num_novel=3, novel_strategy="coverage",
                      coverage_candidates="synthesized", coverage_num_candidates=12, synth_spread_deg=90)
    assert list(real_view_ids(len(poses), cfg)) == [0, 1]
    rows, choice = coverage_views(poses, cfg, SCENE)
    cand = synthesized_candidate_poses(poses[:2], cfg)
    assert cand.shape == (12, 4, 4)
    assert list(rows.view_id) == [7, 8, 9] and not rows.has_gt.any() and (rows.source == "synthesized").all()
    np.testing.assert_allclose(np.stack([np.reshape(p, (4, 4)) for p in rows.pose]), cand[choice.order])
    # The first choice shows the most voxels the real view does not.
    seen = np.union1d(voxels(poses[0]), voxels(poses[1]))
    assert choice.seen_real == len(seen)
    new = [np.setdiff1d(voxels(T), seen).size for T in cand]
    assert choice.order[0] == int(np.argmax(new)) and choice.gains[0] == max(new) > 0
    # One generator: the "around" half of synthesized_poses is the same draw as the candidates.
    same = synthesized_poses(poses[:2], cfg.model_copy(update={"num_novel": 24}))
    np.testing.assert_array_equal(same[12:], cand)
    assert not np.allclose(synthesized_candidate_poses(poses[:2], cfg.model_copy(update={"seed": 1})), cand)


def test_select_views_coverage_needs_a_renderer():
    # (f) A clear error naming the setting; N = 0 needs none (no novel view to choose).
    cfg = ViewsConfig(num_real=1, real_center=0, num_novel=2, novel_strategy="coverage")
    with pytest.raises(ValueError, match=r"views\.novel_strategy='coverage'.*depth_renderer"):
        select_views(dataset_poses(), cfg)
    zero = select_views(dataset_poses(), cfg.model_copy(update={"num_novel": 0}))
    assert list(zero.kind) == ["real"]

