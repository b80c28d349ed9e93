"""LPIPS (Zhang et al., CVPR 2018), AlexNet variant v0.1: SplaTAM's perceptual metric, in plain torch.

SplaTAM scores renders with torchmetrics' ``LearnedPerceptualImagePatchSimilarity(net_type="alex",
normalize=True)``, which is the ``lpips`` package's ``LPIPS(net="alex", version="0.1")`` on inputs
mapped from [0, 1] to [-1, 1]. This module is that network, written out here so that it needs
neither torchvision nor a download; it takes the weights as state dicts (the caller reads the files,
tasks/lpips_weights.py):

* backbone: the five convolutions of torchvision's ImageNet AlexNet ``features`` (conv 11×11/4 → 64,
  max-pool, conv 5×5 → 192, max-pool, conv 3×3 → 384, conv 3×3 → 256, conv 3×3 → 256), module
  indices and parameter names as torchvision's (``features.0.weight`` … ``features.10.bias``), so
  its checkpoint ``alexnet-owt-7be5be79.pth`` loads strictly (its ``classifier.*`` keys are ignored);
* taps: the ReLU output after each of the five convolutions (LPIPS's relu1 … relu5);
* linear layers: one 1×1 convolution without bias per tap (64, 192, 384, 256, 256 → 1), the
  ``lpips`` package's ``weights/v0.1/alex.pth`` (keys ``lin<k>.model.1.weight``).

The distance of images x, y in [0, 1] (:meth:`LPIPS.forward`):

1. x ← 2x − 1 (torchmetrics' ``normalize=True``), then LPIPS's scaling layer
   x ← (x − shift) / scale, shift = (−0.030, −0.088, −0.188), scale = (0.458, 0.448, 0.450) per RGB
   channel (ImageNet statistics in [−1, 1] units);
2. per tap k, features f_k(x), f_k(y) of C_k channels, each unit-normalised over the channels at
   every position: f / (‖f‖₂ + 1e−10);
3. d_k = mean over the H_k × W_k positions of Σ_c w_kc · (f̂_kc(x) − f̂_kc(y))² (the 1×1 linear layer,
   then the spatial average);
4. LPIPS = Σ_k d_k. It is 0 for identical images and symmetric in x and y, exactly.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

#: torchvision AlexNet ``features`` convolutions: (module index, in, out, kernel, stride, padding).
ALEX_CONVS = ((0, 3, 64, 11, 4, 2), (3, 64, 192, 5, 1, 2), (6, 192, 384, 3, 1, 1), (8, 384, 256, 3, 1, 1),
              (10, 256, 256, 3, 1, 1))
#: Channels of the five taps (relu1 … relu5).
TAP_CHANNELS = tuple(c[2] for c in ALEX_CONVS)
#: LPIPS v0.1's scaling layer (``lpips.pretrained_networks``/``lpips.lpips.ScalingLayer``), RGB.
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)
#: LPIPS's ``normalize_tensor`` epsilon.
EPS = 1e-10
#: File name of torchvision's ImageNet AlexNet checkpoint (the hash part is its sha256 prefix).
BACKBONE_FILE = "alexnet-owt-7be5be79.pth"
#: Shortest image side AlexNet's two max-pools leave a non-empty fifth tap for, px.
MIN_SIDE = 31
#: The linear layers' file inside the ``lpips`` package.
LINEAR_RESOURCE = ("weights", "v0.1", "alex.pth")


class AlexNetFeatures(nn.Module):
    """torchvision's AlexNet ``features`` up to the fifth ReLU, same module indices (0 … 11)."""

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for idx, cin, cout, k, s, p in ALEX_CONVS:
            while len(layers) < idx:  # the max-pools between the blocks (indices 2 and 5)
                layers.append(nn.MaxPool2d(kernel_size=3, stride=2))
            layers += [nn.Conv2d(cin, cout, kernel_size=k, stride=s, padding=p), nn.ReLU()]
        self.features = nn.Sequential(*layers)
        #: Module indices of the five taps: the ReLU after each convolution.
        self.taps = tuple(c[0] + 1 for c in ALEX_CONVS)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self.taps:
                out.append(x)
        return out


class LPIPS(nn.Module):
    """AlexNet-LPIPS v0.1 with the given weights (see the module docstring); no gradients, eval mode.

    Args:
        backbone: torchvision AlexNet state dict (at least ``features.0.weight`` … ``features.10.bias``;
            other keys such as ``classifier.*`` are ignored), loaded strictly.
        linear: the lpips package's ``alex.pth`` state dict (``lin0.model.1.weight`` … ``lin4``),
            loaded strictly.

    Raises:
        ValueError: a state dict whose keys or shapes do not match (naming which).
    """

    def __init__(self, backbone: Mapping[str, torch.Tensor], linear: Mapping[str, torch.Tensor]) -> None:
        super().__init__()
        self.net = AlexNetFeatures()
        self.lins = nn.ModuleList(nn.Conv2d(c, 1, kernel_size=1, bias=False) for c in TAP_CHANNELS)
        self.register_buffer("shift", torch.tensor(SHIFT).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(SCALE).view(1, 3, 1, 1))
        feats = {k: v for k, v in backbone.items() if k.startswith("features.")}
        try:
            self.net.load_state_dict(feats, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"LPIPS backbone: not torchvision's AlexNet features ({exc})") from None
        lin = {}
        for k, v in linear.items():
            parts = k.split(".")  # lin<k>.model.1.weight (the 0 is the package's Dropout)
            if len(parts) == 4 and parts[0].startswith("lin") and parts[1:] == ["model", "1", "weight"]:
                lin[f"{parts[0][3:]}.weight"] = v
            else:
                raise ValueError(f"LPIPS linear weights: unexpected key {k!r} (expected lin<k>.model.1.weight)")
        try:
            self.lins.load_state_dict(lin, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"LPIPS linear weights: not lpips v0.1 alex ({exc})") from None
        self.requires_grad_(False)
        self.eval()

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """(B,) LPIPS of (B, 3, H, W) images in [0, 1]."""
        fx = self.net(((2 * x - 1) - self.shift) / self.scale)
        fy = self.net(((2 * y - 1) - self.shift) / self.scale)
        total = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        for a, b, lin in zip(fx, fy, self.lins):
            a = a / (torch.sqrt((a * a).sum(dim=1, keepdim=True)) + EPS)
            b = b / (torch.sqrt((b * b).sum(dim=1, keepdim=True)) + EPS)
            total = total + lin((a - b) ** 2).mean(dim=(1, 2, 3))
        return total

    @torch.no_grad()
    def distance(self, pred: np.ndarray, gt: np.ndarray) -> float | None:
        """LPIPS of two (H, W, 3) images (uint8, or float in [0, 1], clamped as SplaTAM does);
        None when the short side is below :data:`MIN_SIDE` (the fifth tap would be empty)."""
        p, g = (_to_tensor(a, name, self.shift.device) for a, name in ((pred, "pred"), (gt, "gt")))
        if p.shape != g.shape:
            raise ValueError(f"LPIPS: pred {tuple(p.shape)} and gt {tuple(g.shape)} differ in shape")
        if min(p.shape[2:]) < MIN_SIDE:
            return None
        return float(self(p, g)[0])


def _to_tensor(img: np.ndarray, name: str, device: torch.device) -> torch.Tensor:
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"LPIPS {name}: expected (H, W, 3), got shape {a.shape}")
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    t = torch.from_numpy(np.ascontiguousarray(a)).to(device).permute(2, 0, 1)[None]
    return t.clamp(0.0, 1.0)
