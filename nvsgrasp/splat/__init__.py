"""Gaussian splatting on a CPU: model, rasterizers (pure PyTorch, compiled numba), optional gsplat backend, fit,
render, metrics.

Public entry points (numpy in, numpy out):

* :func:`fit_splat` -> :class:`FitResult` (SplaTAM-style mapping with known poses)
* :func:`render_splat` -> :class:`RenderResult` (colour, depth, validity at any poses)
* :func:`image_metrics` (PSNR, MS-SSIM, LPIPS when given the network, depth L1, holes; SplaTAM's definitions)
* :func:`score_renders` -> :class:`RenderScores` (a scene's renders against the dataset: metrics, seen masks)
* :func:`rasterize` (differentiable torch rasterizer, one view)
* :func:`rasterize_numba` (the same, compiled for the CPU; imported on first use, so importing this
  package does not load numba)

See docs/splat.md.
"""

from nvsgrasp.splat.fit import FitResult, fit_splat
from nvsgrasp.splat.metrics import image_metrics, seen_mask
from nvsgrasp.splat.model import PARAM_KEYS, init_gaussians
from nvsgrasp.splat.rasterize import rasterize
from nvsgrasp.splat.render import RenderResult, render_splat
from nvsgrasp.splat.scoring import RenderScores, score_renders

__all__ = [
    "PARAM_KEYS",
    "FitResult",
    "RenderResult",
    "RenderScores",
    "fit_splat",
    "image_metrics",
    "init_gaussians",
    "rasterize",
    "rasterize_numba",
    "render_splat",
    "score_renders",
    "seen_mask",
]


def __getattr__(name: str):
    # rasterize_numba imports numba (and compiles or loads its kernels) only when first asked for.
    if name == "rasterize_numba":
        from nvsgrasp.splat.rasterize_numba import rasterize_numba

        return rasterize_numba
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
