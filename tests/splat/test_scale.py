"""splat.image_scale: reduced images and intrinsics that agree with the full-size camera."""

from __future__ import annotations

import numpy as np
import pytest

from nvsgrasp.config import ConfigError, build_config
from nvsgrasp.geometry import project
from nvsgrasp.splat.scale import ScaledCamera, downscale_depth, downscale_rgb, scaled_camera
from tasks.keys import fit_key, splat_render_key

K = np.array([[600.0, 0.0, 319.5], [0.0, 610.0, 241.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("k", [2, 3, 4])
def test_a_point_seen_at_a_blocks_centre_lands_on_that_reduced_pixel(k):
    rng = np.random.default_rng(k)
    # Points whose full-size projection is the centre of block (i, j): u = k*j + (k-1)/2.
    j, i = rng.integers(0, 640 // k, 50), rng.integers(0, 480 // k, 50)
    u, v = k * j + (k - 1) / 2, k * i + (k - 1) / 2
    z = rng.uniform(0.3, 1.5, 50)
    pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    K2, w, h = scaled_camera(K, 640, 480, k)
    assert (w, h) == (640 // k, 480 // k)
    uv, _ = project(pts, K2)
    np.testing.assert_allclose(uv[:, 0], j, atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], i, atol=1e-9)


def test_scale_one_changes_nothing():
    img = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    cam = ScaledCamera.of(1.0, K, 640, 480)
    assert cam.k == 1 and (cam.width, cam.height) == (640, 480)
    np.testing.assert_array_equal(cam.K, K)
    assert cam.rgb(img) is img


def test_colour_is_the_block_mean_and_the_remainder_is_cropped():
    rgb = np.zeros((5, 7, 3), np.uint8)
    rgb[:2, :2] = [[[0, 10, 200], [2, 20, 200]], [[4, 30, 100], [6, 40, 100]]]
    out = downscale_rgb(rgb, 2)
    assert out.shape == (2, 3, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[0, 0], [3, 25, 150])


def test_depth_takes_a_measured_value_never_one_between_foreground_and_background():
    d = np.zeros((4, 4), np.float32)
    d[:2, :2] = [[0.50, 0.50], [0.90, 0.90]]  # an object's edge: half foreground, half background
    d[:2, 2:] = [[0.70, 0.0], [0.0, 0.0]]  # one pixel of four has depth: too few
    d[2:, :2] = [[0.40, 0.42], [0.44, 0.0]]  # three valid: the median of them
    d[2:, 2:] = [[0.3, 0.6], [0.0, 0.0]]  # exactly half valid: kept, the lower of the two
    out = downscale_depth(d, 2)
    np.testing.assert_allclose(out, [[0.50, 0.0], [0.42, 0.3]])


def test_image_scale_must_be_one_over_a_whole_number():
    assert build_config("smoke", sets=["splat.image_scale=0.25"]).splat.image_scale == 0.25
    with pytest.raises(ConfigError, match=r"splat.image_scale: .*1/k for a whole k"):
        build_config("smoke", sets=["splat.image_scale=0.3"])
    with pytest.raises(ConfigError, match=r"splat.image_scale"):
        build_config("smoke", sets=["splat.image_scale=2"])


def test_image_scale_is_in_both_the_fit_and_the_render_key():
    a, b = build_config("smoke").splat, build_config("smoke", sets=["splat.image_scale=0.5"]).splat
    assert fit_key(a) != fit_key(b) and splat_render_key(a) != splat_render_key(b)
