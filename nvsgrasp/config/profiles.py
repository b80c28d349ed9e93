"""The profiles (sets of overrides on the defaults), overrides from YAML and ``--set``, and
:func:`build_config`, whose errors name the dotted field."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ValidationError

from nvsgrasp.config.sections import PipelineConfig

#: The profiles' names (the flow's ``profile`` parameter and ``--profile`` offer these; = PROFILES' keys, tested).
ProfileName = Literal["paper", "laptop", "demo", "smoke"]

#: Overrides per profile, applied on top of the defaults (and under the user's own overrides).
PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    # The paper's settings; the defaults are already the paper's, except that the synthetic dataset
    # has RealSense-like depth (the noise model matched to a real GraspNet frame, docs/synthetic.md,
    # "Depth noise matched to a real RealSense frame"), as the paper's real depth has.
    "paper": {"dataset": {"synthetic_depth_noise": True}},
    # The paper's settings with the splat fitted, rendered and scored at a quarter of the image size
    # (splat.image_scale, docs/splat.md): a GraspNet-sized scene (1280x720, M = 3, N = 16) in under
    # two minutes, all stages, on a 2-core laptop instead of ~10 min at full size (docs/cost.md,
    # where the figures and what the reduction costs in reconstruction and FC counts are). Its
    # synthetic dataset has the paper profile's matched depth noise.
    "laptop": {"dataset": {"synthetic_depth_noise": True}, "splat": {"image_scale": 0.25}},
    # The README demo on the synthetic dataset: minutes on a laptop.
    "demo": {
        "dataset": {"synthetic_scenes": 3},
        # Joint mapping, one Gaussian per pixel, SplaTAM's learning rates x4, 75 iterations: chosen on
        # bench_splat's fit curve (quality vs iterations and seconds) over the pixels some real view
        # sees; the figures and the command that prints them: docs/splat.md, "Fit quality vs
        # iterations and seconds". Then, measured in SplaTAM's terms on the real views (docs/splat.md,
        # "Reconstruction in SplaTAM's terms"): the opacity logits' rate x4 (0.2), the log-scales'
        # x20 (0.02, then x lr_scale) and the depth term x3: +0.9 dB and depth L1 0.125 -> 0.099 cm
        # on the 3 demo scenes, at the same cost.
        "splat": {"fit": {"iterations": 75, "init_stride": 1, "mapping": "joint", "lr_scale": 4.0,
                          "lr_opacity_logits": 0.2, "lr_log_scales": 0.02, "weight_depth": 3.0}},
    },
    # Small images, few iterations, 2 novel views, the pretrained detector: seconds per scene (7
    # network passes), and still FC grasps and covered objects in every scene, branch and set
    # (tested; the figures are in docs/flow.md).
    "smoke": {
        "dataset": {"synthetic_scenes": 2, "synthetic_width": 160, "synthetic_height": 90},
        "views": {"num_novel": 2},
        "splat": {"fit": {"iterations": 20, "init_stride": 2, "mapping": "joint", "lr_scale": 4.0}},
        "detect": {"num_points": 4096, "max_grasps_per_view": 200},
        "run": {"readings": False},
    },
}


class ConfigError(ValueError):
    """A configuration value was rejected; the message names the dotted field."""


def merge_overrides(base: dict, over: dict) -> dict:
    """``over`` merged into ``base`` section by section (nested dicts merged, other values replaced); new dicts."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_overrides(out[k], v)
        else:
            out[k] = v
    return out


def parse_override(text: str) -> dict[str, Any]:
    """Turn ``section.field=value`` into a nested dict; the value is parsed as YAML (numbers, lists, ...)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.field=value")
    key, raw = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if len(parts) < 2:
        raise ConfigError(f"--set {text!r}: the key must be section.field (e.g. views.num_novel)")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text!r}: value is not valid YAML: {exc}") from None
    if isinstance(value, list):
        value = tuple(value)
    nested: dict[str, Any] = {parts[-1]: value}
    for p in reversed(parts[:-1]):
        nested = {p: nested}
    return nested


def _format_error(exc: ValidationError, source: str) -> str:
    msgs = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<root>"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
        msgs.append(f"{loc}: {msg} (got {err.get('input')!r})" if err["type"] != "missing" else f"{loc}: {msg}")
    return f"{source}: " + "; ".join(msgs)


def build_config(
    profile: str = "paper",
    overrides: dict[str, Any] | None = None,
    sets: list[str] | tuple[str, ...] = (),
    source: str = "config",
) -> PipelineConfig:
    """Defaults ← profile ← ``overrides`` (nested dict, e.g. from YAML) ← ``sets`` (``section.field=value``).

    Raises:
        ConfigError: unknown profile, unknown field, or a rejected value, naming the dotted field.
    """
    if profile not in PROFILES:
        raise ConfigError(f"unknown profile {profile!r}; choose one of {sorted(PROFILES)}")
    data: dict[str, Any] = merge_overrides({}, PROFILES[profile])
    if overrides:
        if not isinstance(overrides, dict):
            raise ConfigError(f"{source}: expected a mapping of sections, got {type(overrides).__name__}")
        data = merge_overrides(data, overrides)
    for s in sets:
        data = merge_overrides(data, parse_override(s))
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_error(exc, source)) from None


def read_overrides(path: str | Path | None = None, sets: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """The user's overrides as one nested dict: a YAML file (read once) under ``--set`` values.

    What a run records and passes on (the flow's ``config`` parameter); :func:`build_config` turns
    it into a validated config.
    """
    overrides: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: config file not found")
        try:
            overrides = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: not valid YAML: {exc}") from None
        if not isinstance(overrides, dict):
            raise ConfigError(f"{p}: expected a mapping of sections, got {type(overrides).__name__}")
    for s in sets:
        overrides = merge_overrides(overrides, parse_override(s))
    return overrides


def load_config(
    profile: str = "paper", path: str | Path | None = None, sets: list[str] | tuple[str, ...] = ()
) -> PipelineConfig:
    """Build a config from a profile, an optional YAML file and ``--set`` overrides."""
    return build_config(profile, read_overrides(path, sets), source=str(path) if path is not None else "config")


def config_to_dict(cfg: BaseModel) -> dict[str, Any]:
    """Plain JSON-able data of a config (tuples become lists); what manifests store."""
    return cfg.model_dump(mode="json")
