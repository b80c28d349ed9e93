"""The rasterizers' shared inputs and outputs: the Gaussians, the camera they are drawn into, and
what a render returns. The four rasterizers (``rasterize``, ``rasterize_numba``, ``rasterize_gsplat``
and the dense reference ``rasterize_dense``) take ``(gaussians, camera)`` and options of their own."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

#: Inria / SplaTAM constants (docs/splat.md, Rasterizer constants).
ALPHA_MAX = 0.99
"""Upper clamp on α (Inria; gsplat uses 0.999)."""
ALPHA_MIN = 1.0 / 255.0
"""Pairs with α below this are skipped (Inria and gsplat)."""
T_STOP = 1e-4
"""A pixel stops before the Gaussian that would take its transmittance below this (Inria and gsplat)."""
EPS2D = 0.3
"""Low-pass added to the 2D covariance, px² (Inria and gsplat)."""
CLAMP_FOV = 1.3  # x/z, y/z clamped to the frustum widened by 30 % (Inria: 1.3·tan(fov/2), gsplat: +0.3·tan)


class Gaussians(NamedTuple):
    """A splat's parameter tensors, in nvsgrasp.splat.model.PARAM_KEYS order (autograd leaves in a fit).

    Attributes:
        means: (N, 3) centres, scene frame, m.
        log_scales: (N, 1) or (N, 3) log standard deviations, log m.
        quats: (N, 4) rotations (w, x, y, z).
        opacity_logits: (N,) opacity logits.
        colors: (N, 3) RGB in [0, 1] (used as is: no activation, as SplaTAM).
    """

    means: torch.Tensor
    log_scales: torch.Tensor
    quats: torch.Tensor
    opacity_logits: torch.Tensor
    colors: torch.Tensor

    @classmethod
    def of(cls, tensors: dict[str, torch.Tensor]) -> Gaussians:
        """From a params dict (nvsgrasp.splat.model.PARAM_KEYS)."""
        return cls(tensors["means"], tensors["log_scales"], tensors["quats"], tensors["opacity_logits"],
                   tensors["colors"])


@dataclass(frozen=True)
class RasterCamera:
    """The view a rasterizer draws: pose, intrinsics, image size and near plane.

    Attributes:
        T_cam_scene: (4, 4) world-to-camera (OpenCV).
        K: (3, 3) intrinsics, px.
        width, height: image size, px.
        near: near-plane cull, m.
    """

    T_cam_scene: torch.Tensor
    K: torch.Tensor
    width: int
    height: int
    near: float = 0.01


@dataclass(frozen=True)
class Projected:
    """Per-Gaussian screen-space quantities of the visible Gaussians of one view (autograd tensors).

    Attributes:
        index: (P,) int64 index into the model's Gaussians, sorted front to back (ascending z).
        mean2d: (P, 2) pixel coordinates (x = column, y = row) of the centres.
        conic: (P, 3) (a, b, c) of Σ₂⁻¹ = [[a, b], [b, c]], px⁻².
        cov2d: (P, 3) (Σxx, Σxy, Σyy) of Σ₂, px².
        opacity: (P,) in (0, 1).
        depth: (P,) camera-frame z of the centres, m.
        radius: (P,) int64 support radius, px (no gradient).
    """

    index: torch.Tensor
    mean2d: torch.Tensor
    conic: torch.Tensor
    cov2d: torch.Tensor
    opacity: torch.Tensor
    depth: torch.Tensor
    radius: torch.Tensor


@dataclass
class RasterOutput:
    """One view's render (autograd tensors).

    Attributes:
        rgb: (H, W, 3) Σ wᵢcᵢ, black background.
        depth: (H, W) Σ wᵢzᵢ, un-normalised accumulated camera z, m (SplaTAM's depth channel).
        alpha: (H, W) Σ wᵢ = 1 − T_final (silhouette).
        projected: the visible Gaussians (for densification statistics).
        pairs: tile-Gaussian pairs of the plan; elements: padded dense elements composited.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    alpha: torch.Tensor
    projected: Projected
    pairs: int
    elements: int
