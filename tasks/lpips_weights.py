"""Where the LPIPS weights are on this machine, read once per process (the render stage's LPIPS).

The network is :class:`nvsgrasp.splat.lpips.LPIPS` (pure: it takes state dicts); this module owns
the two files it needs, which is path handling and so no part of nvsgrasp/ (docs/architecture.md, Layers):

* the linear layers: ``weights/v0.1/alex.pth`` of the installed ``lpips`` package (PyPI, installed
  with ``--no-deps`` by scripts/setup.sh). The file is located through the import system
  (``importlib.util.find_spec``) without importing the package, whose ``__init__`` imports torchvision;
* the AlexNet backbone: torchvision's ImageNet checkpoint ``alexnet-owt-7be5be79.pth``, which no
  package index ships and this machine cannot download. Looked for, first match wins, at
  ``splat.render.lpips_backbone`` (when set), then in the user's torch hub cache
  (``torch.hub.get_dir()/checkpoints/``, where ``torchvision.models.alexnet(weights=...)`` puts it).

Without either file LPIPS is not computed (NaN) and :attr:`LpipsWeights.note` says which paths
were looked at; the report prints it once.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

from nvsgrasp.splat.lpips import BACKBONE_FILE, LINEAR_RESOURCE, LPIPS


@dataclass(frozen=True)
class LpipsWeights:
    """The LPIPS network, or why there is none.

    Attributes:
        model: the network, None when a weights file is missing.
        note: None when ``model`` is there, else ``no AlexNet weights at <paths>`` (or the missing
            lpips package), what the report prints after "LPIPS not computed: ".
        backbone: the backbone file used, None when none was found.
    """

    model: LPIPS | None
    note: str | None
    backbone: Path | None


def backbone_candidates(configured: str | None) -> list[Path]:
    """Where the AlexNet backbone is looked for, in order: the configured path, the torch hub cache."""
    import torch

    out = [Path(configured).expanduser()] if configured else []
    out.append(Path(torch.hub.get_dir()) / "checkpoints" / BACKBONE_FILE)
    return out


def find_backbone(configured: str | None) -> Path | None:
    """The first backbone candidate that is a file, or None."""
    return next((p for p in backbone_candidates(configured) if p.is_file()), None)


def linear_weights_path() -> Path | None:
    """``weights/v0.1/alex.pth`` inside the installed lpips package, or None when it is not installed."""
    spec = importlib.util.find_spec("lpips")
    if spec is None or not spec.submodule_search_locations:
        return None
    for root in spec.submodule_search_locations:
        path = Path(root).joinpath(*LINEAR_RESOURCE)
        if path.is_file():
            return path
    return None


_CACHE: dict[tuple[str, str], LPIPS] = {}


def load_lpips(configured: str | None, device: str = "cpu") -> LpipsWeights:
    """The LPIPS network from the files found (cached per process and file pair), or the note why not.

    Raises:
        ValueError: a file that is there but is not the expected network (naming the file).
    """
    import torch

    linear = linear_weights_path()
    if linear is None:
        return LpipsWeights(None, "the lpips package (its weights/v0.1/alex.pth) is not installed", None)
    backbone = find_backbone(configured)
    if backbone is None:
        looked = ", ".join(str(p) for p in backbone_candidates(configured))
        return LpipsWeights(None, f"no AlexNet weights at {looked}", None)
    key = (str(backbone.resolve()), device)
    if key not in _CACHE:
        states = []
        for path in (backbone, linear):
            try:
                states.append(torch.load(path, map_location="cpu", weights_only=True))
            except Exception as exc:  # noqa: BLE001 (pickle, zip and torch errors for a broken file)
                raise ValueError(f"{path}: not a readable torch state dict ({exc})") from None
        try:
            _CACHE[key] = LPIPS(*states).to(device)
        except ValueError as exc:
            raise ValueError(f"{backbone} / {linear}: {exc}") from None
    return LpipsWeights(_CACHE[key], None, backbone)
