"""Gaussian splatting on a CPU: model, rasterizers (pure PyTorch, compiled numba), optional gsplat backend, fit,
render, metrics.

Public entry points (numpy in, numpy out):

* :func:`fit_splat` -> :class:`FitResult` (SplaTAM-style mapping with known poses)
* :func:`render_splat` -> :class:`RenderResult` (colour, depth, validity at any poses)
* :func:`image_metrics` (PSNR, MS-SSIM, LPIPS when given the network, depth L1, holes; SplaTAM's definitions)
* :func:`score_renders` -> :class:`RenderScores` (a scene's renders against the dataset: metrics, seen masks)
* :func:`rasterize` (differentiable torch rasterizer, one view)
* :func:`rasterize_numba` (the same, compiled for the CPU)

Each name is imported from its module on first use, so importing the package (or a light module of
it, such as :mod:`nvsgrasp.splat.columns`, the render metrics' schema that storage reads) loads
neither torch nor numba.

See docs/splat.md.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

#: Each public name -> the module of this package that defines it.
_HOME = {
    "FitResult": "fit", "fit_splat": "fit",
    "image_metrics": "metrics", "seen_mask": "metrics",
    "PARAM_KEYS": "model", "init_gaussians": "model",
    "rasterize": "rasterize", "rasterize_numba": "rasterize_numba",
    "RenderResult": "render", "render_splat": "render",
    "RenderScores": "scoring", "score_renders": "scoring",
}
__all__ = [  # noqa: RUF022 (as _HOME)
    "FitResult", "fit_splat", "image_metrics", "seen_mask", "PARAM_KEYS", "init_gaussians", "rasterize",
    "rasterize_numba", "RenderResult", "render_splat", "RenderScores", "score_renders",
]
if set(__all__) != set(_HOME):
    raise RuntimeError("nvsgrasp.splat: __all__ and _HOME disagree")


def __getattr__(name: str) -> Any:
    if name in _HOME:
        return getattr(import_module(f"nvsgrasp.splat.{_HOME[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
