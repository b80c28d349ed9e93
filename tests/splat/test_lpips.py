"""AlexNet-LPIPS (nvsgrasp.splat.lpips) and the loading of its weights (tasks/lpips_weights.py).

torchvision's ImageNet AlexNet checkpoint cannot be downloaded here, so the backbone is a file of
random weights with torchvision's key names and shapes, written in tmp_path; the linear layers are
the real ones of the installed ``lpips`` package.
"""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
import torch

from nvsgrasp.splat.lpips import BACKBONE_FILE, LPIPS, AlexNetFeatures
from tasks import lpips_weights

#: torchvision.models.AlexNet's state dict: key -> shape (features.* and classifier.*), from its source.
TORCHVISION_ALEXNET = {
    "features.0.weight": (64, 3, 11, 11), "features.0.bias": (64,),
    "features.3.weight": (192, 64, 5, 5), "features.3.bias": (192,),
    "features.6.weight": (384, 192, 3, 3), "features.6.bias": (384,),
    "features.8.weight": (256, 384, 3, 3), "features.8.bias": (256,),
    "features.10.weight": (256, 256, 3, 3), "features.10.bias": (256,),
    "classifier.1.weight": (4096, 9216), "classifier.1.bias": (4096,),
    "classifier.4.weight": (4096, 4096), "classifier.4.bias": (4096,),
    "classifier.6.weight": (1000, 4096), "classifier.6.bias": (1000,),
}


def _backbone(seed: int = 0, classifier: bool = False) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, shape in TORCHVISION_ALEXNET.items():
        if k.startswith("classifier.") and not classifier:
            continue
        fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else 1
        out[k] = torch.randn(shape, generator=g) / np.sqrt(fan_in) if len(shape) > 1 else 0.01 * torch.randn(
            shape, generator=g)
    return out


@pytest.fixture
def backbone_file(tmp_path):
    path = tmp_path / "weights" / "my_alexnet.pth"
    path.parent.mkdir()
    torch.save(_backbone(classifier=False), path)
    return path


@pytest.fixture
def empty_hub(tmp_path, monkeypatch):
    hub = tmp_path / "hub"
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(hub))
    return hub


def _images(h=64, w=80, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    b = np.clip(a.astype(np.int16) + rng.integers(-40, 41, a.shape), 0, 255).astype(np.uint8)
    return a, b


def test_alexnet_features_load_torchvision_key_names_strictly():
    net = AlexNetFeatures()
    feats = {k: v for k, v in _backbone().items() if k.startswith("features.")}
    assert {k: tuple(v.shape) for k, v in net.state_dict().items()} == {k: tuple(v.shape) for k, v in feats.items()}
    net.load_state_dict(feats, strict=True)  # raises on a missing, extra or mis-shaped key
    # The five taps are the ReLUs after the five convolutions: 64, 192, 384, 256, 256 channels.
    taps = net(torch.zeros(1, 3, 64, 64))
    assert [t.shape[1] for t in taps] == [64, 192, 384, 256, 256]


def test_the_linear_weights_come_from_the_lpips_package():
    path = lpips_weights.linear_weights_path()
    assert path is not None and path.parts[-3:] == ("weights", "v0.1", "alex.pth"), path
    sd = torch.load(path, map_location="cpu", weights_only=True)
    assert {k: tuple(v.shape) for k, v in sd.items()} == {
        f"lin{k}.model.1.weight": (1, c, 1, 1) for k, c in enumerate((64, 192, 384, 256, 256))}


def test_lpips_is_zero_on_itself_positive_otherwise_and_symmetric(backbone_file, empty_hub):
    got = lpips_weights.load_lpips(str(backbone_file))
    assert got.note is None and got.backbone == backbone_file
    a, b = _images()
    assert got.model.distance(a, a) == 0.0
    d_ab, d_ba = got.model.distance(a, b), got.model.distance(b, a)
    assert d_ab > 0 and d_ab == d_ba
    assert got.model.distance(a, np.zeros_like(a)) > d_ab  # farther image, larger distance
    # Images too small for AlexNet's pools give None, not an error.
    assert got.model.distance(a[:20], b[:20]) is None


def test_lpips_takes_the_backbone_from_the_torch_hub_cache(tmp_path, empty_hub):
    (empty_hub / "checkpoints").mkdir(parents=True)
    torch.save(_backbone(classifier=True), empty_hub / "checkpoints" / BACKBONE_FILE)  # a full torchvision file
    got = lpips_weights.load_lpips(None)
    assert got.model is not None and got.backbone == empty_hub / "checkpoints" / BACKBONE_FILE


def test_missing_backbone_note_names_every_path_looked_at(tmp_path, empty_hub):
    configured = tmp_path / "nowhere" / "alexnet.pth"
    got = lpips_weights.load_lpips(str(configured))
    assert got.model is None and got.backbone is None
    assert got.note == f"no AlexNet weights at {configured}, {empty_hub / 'checkpoints' / BACKBONE_FILE}"
    assert lpips_weights.load_lpips(None).note == f"no AlexNet weights at {empty_hub / 'checkpoints' / BACKBONE_FILE}"


def test_a_wrong_backbone_file_is_named(tmp_path, empty_hub):
    bad = tmp_path / "bad.pth"
    torch.save({"features.0.weight": torch.zeros(3, 3)}, bad)
    with pytest.raises(ValueError, match=r"bad\.pth .*not torchvision's AlexNet features"):
        lpips_weights.load_lpips(str(bad))


def test_matches_the_lpips_packages_own_network_on_the_same_weights(monkeypatch):
    """Parity with ``lpips.LPIPS(net="alex", version="0.1")(x, y, normalize=True)`` (SplaTAM's torchmetrics
    call): the package imported with torchvision stubbed by our backbone (same weights) and tqdm stubbed."""
    backbone = _backbone(seed=3)
    ours = LPIPS(backbone, torch.load(lpips_weights.linear_weights_path(), map_location="cpu", weights_only=True))

    def alexnet(pretrained=False, **_):
        net = AlexNetFeatures()
        net.load_state_dict(backbone, strict=True)
        net.features.append(torch.nn.MaxPool2d(3, 2))  # torchvision's last pool (after relu5, unused by LPIPS)
        return net

    tv = types.ModuleType("torchvision")
    tv.models = types.SimpleNamespace(alexnet=alexnet)
    for name, mod in {"torchvision": tv, "torchvision.models": tv.models,
                      "tqdm": types.SimpleNamespace(tqdm=lambda x, *a, **k: x)}.items():
        monkeypatch.setitem(sys.modules, name, mod)
    for name in [m for m in sys.modules if m == "lpips" or m.startswith("lpips.")]:
        monkeypatch.delitem(sys.modules, name)
    import lpips

    try:
        ref = lpips.LPIPS(net="alex", version="0.1", verbose=False)
    finally:  # no package imported against the stubs is left for later tests
        for name in [m for m in sys.modules if m == "lpips" or m.startswith("lpips.")]:
            sys.modules.pop(name)
    a, b = _images(72, 96, seed=5)
    x, y = (torch.from_numpy(i.astype(np.float32) / 255).permute(2, 0, 1)[None] for i in (a, b))
    with torch.no_grad():
        expected = float(ref(x, y, normalize=True).squeeze())
    assert expected > 1e-3
    assert ours.distance(a, b) == pytest.approx(expected, rel=1e-5)
