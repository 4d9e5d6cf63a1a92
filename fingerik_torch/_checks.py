"""Input checks shared by the public entry points and the solvers' settings."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.autograd.forward_ad as forward_ad
from torch import Tensor

SUPPORTED_DTYPES = (torch.float32, torch.float64)


def check_points(value: object, name: str, event_shape: tuple[int, ...], meaning: str, device: torch.device) -> Tensor:
    """Check that ``value`` is a float32 or float64 tensor of shape ``(..., *event_shape)`` on ``device``.

    Half precision (float16, bfloat16) is refused everywhere: its 3 (2) significant digits cannot hold a
    fingertip to the 1 um of the solvers' float32 tolerance, and its range overflows in their steps.

    Raises:
        TypeError: not a tensor, or not float32 / float64.
        ValueError: wrong trailing shape, or on another device than the finger.
    """
    expected = "(..., " + ", ".join(map(str, event_shape)) + ")"
    if not isinstance(value, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {expected} = {meaning}, got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor (float32 or float64), got {value.dtype}")
    if value.dtype not in SUPPORTED_DTYPES:
        raise TypeError(
            f"{name} must be float32 or float64, got {value.dtype}: half precision cannot hold a fingertip "
            "to the solvers' tolerance; convert it with .float() or .double()"
        )
    if value.dim() < len(event_shape) or tuple(value.shape[-len(event_shape) :]) != event_shape:
        raise ValueError(f"{name} must have shape {expected} = {meaning}, got {tuple(value.shape)}")
    if value.device != device:
        raise ValueError(f"{name} is on {value.device} but the finger is on {device}; move one with .to()")
    return value


def check_storage_dtype(dtype: object) -> None:
    """The dtype a model stores its geometry in: float32 or float64 (see ``check_points`` on half precision).

    Raises:
        TypeError: any other dtype.
    """
    if dtype not in SUPPORTED_DTYPES:
        raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")


def check_conversion(fn: Callable[[Tensor], Tensor], model: str) -> None:
    """Refuse a conversion of a model's geometry to half precision (``.half()``, ``.bfloat16()``,
    ``.to(torch.float16)``), the way round the storage check: ``fn`` is the function ``nn.Module._apply``
    applies to every tensor, tried on a float64 scalar before any tensor is changed.

    Raises:
        TypeError: ``fn`` turns float64 into any dtype but float32 or float64.
    """
    dtype = fn(torch.zeros((), dtype=torch.float64)).dtype
    if dtype not in SUPPORTED_DTYPES:
        raise TypeError(
            f"{model} cannot be converted to {dtype}: it stores its geometry in float32 or float64 (half precision "
            "cannot hold a fingertip to the solvers' tolerance); use .float() or .double()"
        )


def check_tolerance(name: str, value: object) -> None:
    """A fingertip tolerance: a finite number > 0 metres, or None for the dtype's default.

    Raises:
        ValueError: NaN, infinite, <= 0, or not a number (``name`` in the message, e.g. ``"DLSSettings.tolerance"``).
    """
    if value is None:
        return
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a finite number > 0 metres (or None for the default), got {value!r}")


def check_count(name: str, value: object, minimum: int, optional: bool = False) -> None:
    """An integer setting (iterations, chunk sizes) of at least ``minimum``; None too where ``optional``.

    Raises:
        ValueError: not an int (a float such as 1.5, a bool), or below ``minimum``.
    """
    if value is None and optional:
        return
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= minimum):
        alternative = " (or None for the default)" if optional else ""
        raise ValueError(f"{name} must be an int >= {minimum}{alternative}, got {value!r}")


def nothing_traced() -> bool:
    """No ``torch.func`` transform runs and no forward-mode AD level is open (where torch does not say, one may
    be): no tensor can carry a derivative that autograd's ``requires_grad`` does not show."""
    return not torch._C._functorch.peek_interpreter_stack() and getattr(forward_ad, "_current_level", 0) < 0
