"""The fit's Adam against ``torch.optim.Adam``: bit-identical parameters and moments, step for step."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from nvsgrasp.splat.adam import Adam
from nvsgrasp.splat.strategy import append_gaussians, remove_gaussians


def _pair(seed: int):
    gen = torch.Generator().manual_seed(seed)
    init = {"means": torch.randn(50, 3, generator=gen), "opacity_logits": torch.randn(50, generator=gen),
            "quats": torch.randn(50, 4, generator=gen)}
    lrs = {"means": 1e-4, "opacity_logits": 0.05, "quats": 1e-3}
    models, opts = [], []
    for cls in (Adam, torch.optim.Adam):
        params = {k: torch.nn.Parameter(v.clone()) for k, v in init.items()}
        groups = [{"params": [p], "lr": lrs[k], "name": k} for k, p in params.items()]
        models.append(params)
        opts.append(cls(groups, betas=(0.9, 0.999), eps=1e-15))
    return models, opts, gen


@pytest.mark.parametrize("seed", [0, 1])
def test_steps_match_torch_adam_bit_for_bit_through_prune_append_and_reset(seed):
    (ours, theirs), (opt_ours, opt_theirs), gen = _pair(seed)
    for step in range(40):
        n = ours["means"].shape[0]
        grads = {k: torch.randn(p.shape, generator=gen) * 10.0 ** float(torch.randint(-6, 2, (), generator=gen))
                 for k, p in ours.items()}
        for params, opt in ((ours, opt_ours), (theirs, opt_theirs)):
            for k, p in params.items():
                p.grad = None if (k == "quats" and step % 7 == 3) else grads[k].clone()  # a step without one
            if step == 12:  # prune between backward and step, as the fit does
                remove_gaussians(params, opt, torch.arange(n) % 3 != 0)
            opt.step()
            if step == 20:  # a new view: densify, then a fresh optimiser state (SplaTAM)
                new = {k: torch.full((5, *p.shape[1:]), 0.5) for k, p in params.items()}
                append_gaussians(params, opt, new)
                opt.state.clear()
            opt.zero_grad(set_to_none=True)
        for k in ours:
            assert torch.equal(ours[k], theirs[k]), (step, k)
            st_ours, st_theirs = opt_ours.state.get(ours[k], {}), opt_theirs.state.get(theirs[k], {})
            assert st_ours.keys() == st_theirs.keys()
            for s in ("exp_avg", "exp_avg_sq"):
                if s in st_ours:
                    assert torch.equal(st_ours[s], st_theirs[s]), (step, k, s)
    assert ours["means"].shape[0] < 50 + 5  # the prune and the append both happened


def test_rejects_a_group_without_lr():
    with pytest.raises(ValueError, match=r"param_groups\[0\] needs 'params' and 'lr'"):
        Adam([{"params": [torch.nn.Parameter(torch.zeros(2))]}])


def test_a_fit_does_not_import_torch_dynamo():
    code = ("import sys, numpy as np\n"
            "from nvsgrasp.config import build_config\n"
            "from nvsgrasp.splat import fit_splat\n"
            "cfg = build_config('smoke').splat\n"
            "K = np.array([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]])\n"
            "rgb = np.full((1, 24, 32, 3), 128, np.uint8); depth = np.full((1, 24, 32), 0.6, np.float32)\n"
            "fit_splat(rgb, depth, np.eye(4)[None], K, cfg)\n"
            "print('torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"
