"""Input checks shared by the public entry points."""

from __future__ import annotations

import torch
from torch import Tensor


def check_points(value: object, name: str, event_shape: tuple[int, ...], meaning: str, device: torch.device) -> Tensor:
    """Check that ``value`` is a floating tensor of shape ``(..., *event_shape)`` on ``device``.

    Raises:
        TypeError: not a tensor, or not floating point.
        ValueError: wrong trailing shape, or on another device than the finger.
    """
    expected = "(..., " + ", ".join(map(str, event_shape)) + ")"
    if not isinstance(value, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {expected} = {meaning}, got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor (float32 or float64), got {value.dtype}")
    if value.dim() < len(event_shape) or tuple(value.shape[-len(event_shape) :]) != event_shape:
        raise ValueError(f"{name} must have shape {expected} = {meaning}, got {tuple(value.shape)}")
    if value.device != device:
        raise ValueError(f"{name} is on {value.device} but the finger is on {device}; move one with .to()")
    return value
