"""Adam for the splat fit: the update of Kingma & Ba (2015, Algorithm 1, with the ε outside the bias-corrected
square root, as torch's ``Adam``), without ``torch.optim``.

Why not ``torch.optim.Adam``: the first construction of any ``torch.optim`` optimiser imports
``torch._dynamo`` (torch 2.13), 2.4 CPU-s in every process that fits a splat (docs/measurements.md, Flow
and runners), and the fit needs none of it. The update below runs the same tensor operations in the same order
as torch's single-tensor CPU path (``foreach=False``, torch's default on CPU), so a fit is bit-identical
with either; tests/splat/test_adam.py checks it against ``torch.optim.Adam`` step for step.

The interface is the part of ``torch.optim.Optimizer`` the fit and :mod:`nvsgrasp.splat.strategy` use:
``param_groups`` (dicts with ``params``, ``lr`` and any extra keys, e.g. ``name``), ``state`` (parameter
-> ``{"step", "exp_avg", "exp_avg_sq"}``, created at a parameter's first step; ``{}`` before),
``zero_grad`` and ``step``.
"""

from __future__ import annotations

from collections import defaultdict

import torch


class Adam:
    """Adam with per-group learning rates; no weight decay, no AMSGrad (the SplaTAM mapping uses neither)."""

    def __init__(self, param_groups: list[dict], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        for i, group in enumerate(param_groups):
            if "params" not in group or "lr" not in group:
                raise ValueError(f"Adam: param_groups[{i}] needs 'params' and 'lr', got keys {sorted(group)}")
        self.param_groups = [{**g, "params": list(g["params"])} for g in param_groups]
        self.betas = (float(betas[0]), float(betas[1]))
        self.eps = float(eps)
        self.state: defaultdict[torch.Tensor, dict] = defaultdict(dict)  # as torch's: {} for a parameter without

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        for group in self.param_groups:
            lr = group["lr"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state.get(p)
                if not state:
                    state = self.state[p] = {
                        "step": torch.tensor(0.0),  # a tensor, as torch keeps it
                        "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                        "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                    }
                state["step"] += 1
                step, exp_avg, exp_avg_sq, grad = state["step"].item(), state["exp_avg"], state["exp_avg_sq"], p.grad
                exp_avg.lerp_(grad, 1 - beta1)
                exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                step_size = lr / (1 - beta1**step)
                denom = (exp_avg_sq.sqrt() / (1 - beta2**step) ** 0.5).add_(self.eps)
                p.addcdiv_(exp_avg, denom, value=-step_size)
