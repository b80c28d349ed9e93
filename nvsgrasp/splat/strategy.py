"""Densification and pruning of the fit (SplaTAM's rules), and the two edits they make to the model.

The model is a dict of leaf parameters, one optimiser parameter group per key (the group's
``"name"`` is the key). Removing or adding Gaussians changes the number of rows of every parameter,
so the optimiser's per-row state (Adam's ``exp_avg`` and ``exp_avg_sq``) must change with it:

* :func:`remove_gaussians`: keep a boolean mask of rows in the parameters, their gradients and the
  optimiser state together (pruning, which runs between the backward and the step).
* :func:`append_gaussians`: add rows to the parameters, with zero optimiser state for them
  (densification).

:class:`SplaTAMStrategy` decides when and what: densification when a view is added, pruning every
``prune_every`` iterations of a view's loop up to ``prune_until``, settings from :class:`SplatFitConfig`
(docs/splat.md, Fit).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import numpy as np
import torch

from nvsgrasp.config import SplatFitConfig
from nvsgrasp.splat.adam import Adam

#: Per-row state tensors of Adam (the scalar ``step`` is shared by all rows and left as it is).
_ROW_STATE = ("exp_avg", "exp_avg_sq")


def _replace(params: dict[str, torch.Tensor], optimizer: Adam, name: str,
             new: torch.Tensor, edit_state: Callable[[torch.Tensor], torch.Tensor]) -> torch.nn.Parameter:
    """Put ``new`` in place of ``params[name]`` in the dict and in its group, moving its state with ``edit_state``."""
    old = params[name]
    p = torch.nn.Parameter(new, requires_grad=old.requires_grad)
    group = next(g for g in optimizer.param_groups if g.get("name") == name)
    group["params"] = [p]
    state = optimizer.state.pop(old, None)
    if state:
        optimizer.state[p] = {k: edit_state(v) if k in _ROW_STATE else v for k, v in state.items()}
    params[name] = p
    return p


@torch.no_grad()
def remove_gaussians(params: dict[str, torch.Tensor], optimizer: Adam, keep: torch.Tensor) -> None:
    """Keep only the rows where ``keep`` is True, in place: parameters, their gradients, optimiser state.

    Args:
        params: name -> (N, ...) leaf parameter; each the only member of the ``optimizer`` group
            whose ``"name"`` is that key. Entries are replaced by new parameters of the kept rows.
        optimizer: :class:`nvsgrasp.splat.adam.Adam`; its per-row state (``exp_avg``, ``exp_avg_sq``) is
            sliced the same way, other state (``step``) kept. Parameters without state yet (no step
            taken, or never a gradient) just get the new parameter.
        keep: (N,) bool.
    """
    for name in list(params):
        grad = params[name].grad
        p = _replace(params, optimizer, name, params[name].detach()[keep], lambda s: s[keep])
        p.grad = None if grad is None else grad[keep]


@torch.no_grad()
def append_gaussians(params: dict[str, torch.Tensor], optimizer: Adam,
                     new: dict[str, torch.Tensor]) -> None:
    """Append the rows of ``new`` (same keys, same trailing shapes) to ``params``, in place.

    The optimiser's per-row state gets zero rows for them (Adam's moments of a fresh parameter);
    gradients are dropped (a new parameter has none). Arguments as :func:`remove_gaussians`.
    """
    for name in list(params):
        extra = new[name].to(params[name])
        _replace(params, optimizer, name, torch.cat([params[name].detach(), extra]),
                 partial(_with_zero_rows, n=len(extra)))


def _with_zero_rows(state: torch.Tensor, n: int) -> torch.Tensor:
    return torch.cat([state, state.new_zeros((n, *state.shape[1:]))])


def densify_mask(alpha: np.ndarray, depth_acc: np.ndarray, gt: np.ndarray, cfg: SplatFitConfig) -> np.ndarray:
    """SplaTAM's ``add_new_gaussians`` mask (docs/splat.md, Fit), (H, W) bool.

    True where GT depth > 0 and either the rendered silhouette ``alpha`` < ``cfg.densify_silhouette``
    or the render lies behind the GT (``depth_acc`` > GT) by more than
    ``cfg.densify_depth_error_factor`` × the median depth error over all pixels (zeros included).
    """
    has = gt > 0
    err = np.abs(gt - depth_acc) * has
    behind = (depth_acc > gt) & (err > cfg.densify_depth_error_factor * np.median(err))
    return ((alpha < cfg.densify_silhouette) | behind) & has


class SplaTAMStrategy:
    """SplaTAM's densification and pruning with known poses (docs/splat.md, Fit).

    Called by the fit at two points: :meth:`add_view` before a view's mapping loop (every view
    after the first), :meth:`step_post_backward` after each backward, before the optimiser step.

    Args:
        cfg: the ``densify*``, ``prune*``, ``scene_radius_depth_ratio`` and ``init_*`` settings.
        first_depth: (H, W) depth of view 0, m: scene radius = its maximum / ``scene_radius_depth_ratio``.
    """

    def __init__(self, cfg: SplatFitConfig, first_depth: np.ndarray) -> None:
        self.cfg = cfg
        self.scene_radius = float(first_depth.max()) / cfg.scene_radius_depth_ratio
        self.max_log_scale = math.log(cfg.prune_big_fraction * self.scene_radius)
        o = cfg.prune_opacity
        self.min_logit = math.log(o / (1.0 - o)) if o > 0 else -math.inf

    def add_view(
        self,
        params: dict[str, torch.Tensor],
        optimizer: Adam,
        render: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
        gaussians_at: Callable[[np.ndarray | None], dict[str, torch.Tensor]],
        gt_depth: np.ndarray,
    ) -> int:
        """Densify a new view in, then reset the optimiser (SplaTAM: a fresh Adam for every mapped frame).

        Args:
            params, optimizer: as :func:`append_gaussians`.
            render: ``render(params)`` -> (rgb, Σwz, alpha) of the new view (called without gradients).
            gaussians_at: ``gaussians_at(mask)`` -> new Gaussians at the view's ``init_stride`` grid
                pixels where ``mask`` (None = all of them).
            gt_depth: (H, W) GT depth of the view, m.

        Returns:
            the number of Gaussians added.
        """
        mask = None
        if self.cfg.densify:  # else no silhouette test: the view's whole grid
            with torch.no_grad():
                _, depth_acc, alpha = render(params)
            mask = densify_mask(alpha.cpu().numpy(), depth_acc.cpu().numpy(), gt_depth, self.cfg)
        new = gaussians_at(mask)
        append_gaussians(params, optimizer, new)
        optimizer.state.clear()
        return int(new["means"].shape[0])

    def step_post_backward(self, params: dict[str, torch.Tensor], optimizer: Adam, i: int) -> int:
        """Prune at iteration ``i`` of a view's loop when ``i`` % ``prune_every`` = 0 and ``i`` ≤ ``prune_until``.

        Removes Gaussians with opacity < ``prune_opacity`` or largest σ > ``prune_big_fraction`` ×
        scene radius, with their gradients and optimiser state (:func:`remove_gaussians`).

        Returns:
            the number of Gaussians removed.
        """
        if i % self.cfg.prune_every != 0 or i > self.cfg.prune_until:
            return 0
        with torch.no_grad():
            keep = (params["opacity_logits"] >= self.min_logit) & (
                params["log_scales"].max(dim=1).values <= self.max_log_scale
            )
        removed = int((~keep).sum())
        if removed:
            remove_gaussians(params, optimizer, keep)
        return removed
