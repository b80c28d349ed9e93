"""The detector registry: :data:`DETECTORS` maps a name to a factory, :func:`get_detector` returns the
(cached) instance. The factories import their detector (and torch) only when called."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from nvsgrasp.detect.base import Detector

__all__ = ["DETECTORS", "get_detector"]


def _contact_graspnet() -> Detector:
    from nvsgrasp.detect.contact_graspnet import ContactGraspNetDetector

    return ContactGraspNetDetector()


def _antipodal() -> Detector:
    from nvsgrasp.detect.antipodal import AntipodalDetector

    return AntipodalDetector()


def _graspnet_baseline() -> Detector:
    from nvsgrasp.detect.graspnet_baseline import GraspNetBaselineDetector

    return GraspNetBaselineDetector()


#: Detector name -> factory (imports torch models lazily).
DETECTORS: dict[str, Callable[[], Detector]] = {
    "contact_graspnet": _contact_graspnet,
    "antipodal": _antipodal,
    "graspnet_baseline": _graspnet_baseline,
}
_INSTANCES: dict[str, Detector] = {}


def get_detector(name: str) -> Detector:
    """The detector registered as ``name`` (one instance per process).

    Raises:
        ValueError: unknown name, listing the registered ones.
    """
    if name not in DETECTORS:
        raise ValueError(f"detect.detector: unknown detector {name!r}; choose one of {sorted(DETECTORS)}")
    if name not in _INSTANCES:
        _INSTANCES[name] = DETECTORS[name]()
    return _INSTANCES[name]
