"""Typed, frozen configuration: one pydantic model per stage, composed into :class:`PipelineConfig`.

Defaults are the paper's settings (Kashyap, Andreasson, Stoyanov, RSS 2024 workshop; the table in
docs/architecture.md, "The paper's settings") unless a field says otherwise. Every field has its
unit in its name or docstring. A typo in a YAML file or a ``--set`` override fails at load with the
field's dotted name (``extra="forbid"``).

Profiles (``paper``, ``demo``, ``smoke``) are sets of overrides on these defaults; see
:data:`PROFILES` and :func:`load_config`.
"""

from nvsgrasp.config.profiles import (
    PROFILES,
    ConfigError,
    ProfileName,
    build_config,
    config_to_dict,
    load_config,
    merge_overrides,
    parse_override,
    read_overrides,
)
from nvsgrasp.config.sections import (
    AntipodalConfig,
    ContactGraspNetConfig,
    DatasetConfig,
    DetectConfig,
    EvaluateConfig,
    GraspNetBaselineConfig,
    PipelineConfig,
    PostprocessConfig,
    RunConfig,
    SplatConfig,
    SplatFitConfig,
    SplatRenderConfig,
    ViewsConfig,
)

__all__ = [
    "PROFILES", "AntipodalConfig", "ConfigError", "ContactGraspNetConfig", "DatasetConfig", "DetectConfig",
    "EvaluateConfig", "GraspNetBaselineConfig", "PipelineConfig", "PostprocessConfig", "ProfileName", "RunConfig",
    "SplatConfig", "SplatFitConfig", "SplatRenderConfig", "ViewsConfig", "build_config", "config_to_dict",
    "load_config", "merge_overrides", "parse_override", "read_overrides",
]
