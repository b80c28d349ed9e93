"""Payload codecs: round trips, plain-library readability, and errors that name the file."""

import numpy as np
import pandas as pd
import pytest

from nvsgrasp.grasps import GraspSet
from storage import ArtifactError, ArtifactStore, codecs


def _grasps(n=5):
    rng = np.random.default_rng(0)
    R = np.stack([np.eye(3)] * n)
    return GraspSet.create(R, rng.normal(size=(n, 3)), width=0.05, score=rng.random(n), object_id=np.arange(n),
                           view_id=np.arange(n), view_kind="novel", detector="antipodal").with_extra(set="real+nvs")


def test_grasps_round_trip_and_open_with_pandas(tmp_path):
    store = ArtifactStore(tmp_path)
    g = _grasps()
    ref = store.save("post-nms", "0000", "0123456789abcdef", codecs.encode_grasps(g))
    back = codecs.read_grasps(store, ref)
    np.testing.assert_array_equal(back.translation, g.translation)
    np.testing.assert_array_equal(back.rotation, g.rotation)
    assert list(back.extra["set"]) == ["real+nvs"] * 5 and list(back.view_kind) == ["novel"] * 5
    # plain pandas, no nvsgrasp: the 17 columns by name plus provenance
    df = pd.read_parquet(f"{ref.uri}/grasps.parquet")
    assert {"score", "r00", "r22", "tx", "object_id", "view_id", "view_kind", "detector", "set"} <= set(df.columns)
    assert df["tx"].dtype == np.float64 and df["object_id"].dtype == np.int64


def test_render_round_trip_and_open_with_numpy(tmp_path):
    store = ArtifactStore(tmp_path)
    rgb = np.random.default_rng(1).integers(0, 255, size=(2, 6, 8, 3), dtype=np.uint8)
    depth = np.full((2, 6, 8), 0.5, np.float32)
    metrics = pd.DataFrame({"view_id": [3, 4], "kind": ["real", "novel"], "psnr": [30.0, 25.0],
                            "ms_ssim": [0.9, 0.8], "lpips": [None, None], "depth_l1": [0.01, 0.02],
                            "psnr_seen": [31.0, 26.0], "depth_l1_seen": [0.01, 0.01], "seen_fraction": [1.0, 0.9]})
    ref = store.save("render", "0000", "0123456789abcdef",
                     codecs.encode_render(np.array([3, 4]), rgb, depth, depth > 0, metrics, np.eye(3),
                                          seen=np.stack([depth[0] > 0, depth[1] < 0])))
    arr = codecs.read_render(store, ref)
    np.testing.assert_array_equal(arr["rgb"], rgb)
    assert arr["depth"].dtype == np.float32 and arr["valid"].all()
    with np.load(f"{ref.uri}/render.npz") as z:
        assert sorted(z.files) == ["K", "depth", "rgb", "seen", "valid", "view_ids"]
    np.testing.assert_array_equal(arr["K"], np.eye(3))
    assert arr["seen"].dtype == bool and arr["seen"][0].all() and not arr["seen"][1].any()
    m = codecs.read_metrics(store, ref)
    assert m["lpips"].isna().all() and list(m["view_id"]) == [3, 4]


def test_render_shape_errors():
    with pytest.raises(ValueError, match=r"render rgb: expected \(2, H, W, 3\) uint8"):
        codecs.encode_render(np.array([1, 2]), np.zeros((2, 4, 4, 3), np.float32), np.zeros((2, 4, 4)), None,
                             pd.DataFrame(), np.eye(3))


def test_splat_round_trip(tmp_path):
    store = ArtifactStore(tmp_path)
    params = {"means": np.zeros((4, 3), np.float32), "opacities": np.ones(4, np.float32)}
    history = {"loss": np.linspace(1, 0, 10)}
    ref = store.save("splat", "0000", "0123456789abcdef", codecs.encode_splat(params, history))
    p, h = codecs.read_splat(store, ref)
    assert sorted(p) == ["means", "opacities"] and sorted(h) == ["loss"]
    np.testing.assert_array_equal(h["loss"], history["loss"])


def test_views_poses_round_trip(tmp_path):
    store = ArtifactStore(tmp_path)
    poses = np.stack([np.eye(4), np.diag([1.0, -1.0, -1.0, 1.0])])
    poses[1, :3, 3] = [0.1, 0.2, 0.3]
    views = pd.DataFrame({"view_id": [1, 2], "kind": ["real", "novel"], "pose": codecs.poses_to_column(poses),
                          "has_gt": [True, False], "source": ["dataset", "synthesized"]})
    ref = store.save("views", "0000", "0123456789abcdef", codecs.encode_views(views))
    back = codecs.read_views(store, ref)
    np.testing.assert_array_equal(codecs.column_to_poses(back["pose"]), poses)
    with pytest.raises(ValueError, match=r"views table: missing column\(s\) \['source'\]"):
        codecs.encode_views(views.drop(columns=["source"]))


def test_missing_column_error_names_the_file(tmp_path):
    store = ArtifactStore(tmp_path)
    df = _grasps().to_frame().drop(columns=["view_id"])
    ref = store.save("detect", "0042", "0123456789abcdef", {"grasps.parquet": codecs.encode_table(df)})
    with pytest.raises(ArtifactError, match=r"scenes/0042/detect/0123456789abcdef/grasps\.parquet: missing column"):
        codecs.read_grasps(store, ref)


def test_garbage_payload_error_names_the_file(tmp_path):
    store = ArtifactStore(tmp_path)
    ref = store.save("eval-raw", "0000", "0123456789abcdef", {"eval.parquet": b"nope", "summary.parquet": b"no"})
    with pytest.raises(ArtifactError, match=r"eval\.parquet: not a readable Parquet file"):
        codecs.read_eval(store, ref)
    with pytest.raises(ArtifactError, match=r"x\.npz: not a readable NPZ"):
        codecs.decode_arrays(b"nope", "x.npz")


def test_object_arrays_are_refused():
    with pytest.raises(ValueError, match="object arrays"):
        codecs.encode_arrays({"names": np.array(["a", None], dtype=object)})
