"""The torch device of a stage's ``device`` setting (``auto``, ``cpu`` or ``cuda``), for splat and detect.

torch is imported only when a device is resolved, so importing this module stays light.
"""

from __future__ import annotations

__all__ = ["resolve_device"]


def resolve_device(device: str, field: str) -> str:
    """``auto`` → ``cuda`` if torch sees a CUDA device, else ``cpu``; ``cpu`` and ``cuda`` as given.

    Args:
        device: the setting's value.
        field: its dotted config field (``splat.device``), named in the error.

    Raises:
        ValueError: ``cuda`` where torch sees no CUDA device.
    """
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{field} = 'cuda' but torch sees no CUDA device")
    return device
