"""Fitting and rendering at a reduced image scale (``splat.image_scale``): images and intrinsics.

At ``image_scale = 1/k`` (k a whole number) every dataset image is reduced by k in each direction
before the fit, and the splat is rendered and scored at that size; the detector then gets its
point clouds from those renders (docs/splat.md, "Image scale").

* Size: ``W // k`` × ``H // k``; a remainder of fewer than k columns or rows is cropped off the right
  and bottom edges.
* Colour: the mean of each k × k block (area averaging), rounded to uint8.
* Depth: of each block's valid depths (> 0), the lower median, so the value is one the sensor
  measured and a block across an object's edge takes the foreground or the background, never a
  depth between them (a mean would make "flying" points there); 0 where fewer than half of the
  block's pixels have depth.
* Intrinsics: the reduced pixel j covers the full-size pixels k·j … k·j + k − 1, whose centre is at
  x = k·j + (k − 1)/2 in the full image's integer-pixel convention (nvsgrasp.geometry.project:
  u = fx·X/Z + cx). So fx' = fx / k and cx' = (cx − (k − 1)/2) / k, and the same for y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def scale_factor(image_scale: float) -> int:
    """The whole-number reduction k of ``image_scale`` = 1/k (SplatConfig checks that it is one)."""
    return max(1, round(1.0 / image_scale))


def scaled_camera(K: np.ndarray, width: int, height: int, k: int) -> tuple[np.ndarray, int, int]:
    """(K', width', height') of the images reduced by ``k`` (module docstring)."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    if k == 1:
        return K2, int(width), int(height)
    off = (k - 1) / 2.0
    K2[0, 0] /= k
    K2[1, 1] /= k
    K2[0, 1] /= k
    K2[0, 2] = (K2[0, 2] - off) / k
    K2[1, 2] = (K2[1, 2] - off) / k
    return K2, int(width) // k, int(height) // k


def _blocks(img: np.ndarray, k: int) -> np.ndarray:
    """(H, W, ...) -> (H//k, W//k, k*k, ...) blocks, the remainder cropped."""
    h, w = img.shape[0] // k, img.shape[1] // k
    if h < 1 or w < 1:
        raise ValueError(f"splat.image_scale: a {img.shape[1]}x{img.shape[0]} image reduced by {k} has no pixels")
    x = img[: h * k, : w * k].reshape(h, k, w, k, *img.shape[2:])
    x = np.moveaxis(x, 2, 1)  # (h, w, k, k, ...)
    return x.reshape(h, w, k * k, *img.shape[2:])


def downscale_rgb(rgb: np.ndarray, k: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (H//k, W//k, 3) uint8, each pixel the mean of its k × k block."""
    if k == 1:
        return rgb
    return np.clip(_blocks(np.asarray(rgb, np.float32), k).mean(axis=2) + 0.5, 0, 255).astype(np.uint8)


def downscale_depth(depth: np.ndarray, k: int) -> np.ndarray:
    """(H, W) float depth, m (0 = none) -> (H//k, W//k): each block's lower median of its valid depths,
    0 where fewer than half of the block has depth (module docstring)."""
    if k == 1:
        return depth
    b = _blocks(np.asarray(depth, np.float32), k)
    valid = b > 0
    n = valid.sum(axis=2)
    s = np.sort(np.where(valid, b, np.inf), axis=2)  # valid depths first, ascending
    pick = np.take_along_axis(s, np.maximum(n - 1, 0)[..., None] // 2, axis=2)[..., 0]
    return np.where(2 * n >= k * k, pick, 0.0).astype(np.float32)


@dataclass(frozen=True)
class ScaledCamera:
    """A camera's images at ``splat.image_scale``: the reduced intrinsics and size, and the reductions.

    Example:
        >>> cam = ScaledCamera.of(0.25, scene.K, 1280, 720)
        >>> cam.width, cam.height, cam.rgb(scene.rgb(0)).shape
        (320, 180, (180, 320, 3))
    """

    k: int
    K: np.ndarray
    width: int
    height: int

    @classmethod
    def of(cls, image_scale: float, K: np.ndarray, width: int, height: int) -> ScaledCamera:
        k = scale_factor(image_scale)
        K2, w, h = scaled_camera(K, width, height, k)
        return cls(k, K2, w, h)

    def rgb(self, img: np.ndarray) -> np.ndarray:
        return downscale_rgb(img, self.k)

    def depth(self, img: np.ndarray) -> np.ndarray:
        return downscale_depth(img, self.k)
