"""What ``solve_exact``'s latency path on Python floats (``fingerik_torch.solve.exact_scalar``) shares with its
caller: the most targets it serves (``SCALAR_MAX_TARGETS``) and the result tensors made from its numbers
(``tensor_of``)."""

from __future__ import annotations

from array import array
from collections.abc import Iterable

import torch
from torch import Tensor

__all__ = ["SCALAR_MAX_TARGETS", "tensor_of"]

SCALAR_MAX_TARGETS = 8
_ARRAY_CODES = {torch.float64: "d", torch.float32: "f", torch.int32: "i", torch.int8: "b"}


def tensor_of(values: Iterable[float], dtype: torch.dtype, shape: tuple[int, ...], device: torch.device) -> Tensor:
    """A tensor of ``shape`` on ``device`` holding the Python numbers ``values`` (float64/float32/int32/int8).

    On the CPU it shares the memory of one ``array``: ``torch.frombuffer`` costs a third of ``torch.tensor``
    of a list, which matters on the latency paths.
    """
    buffer = array(_ARRAY_CODES[dtype], values)
    if not buffer:
        return torch.empty(shape, dtype=dtype, device=device)
    tensor = torch.frombuffer(buffer, dtype=dtype).view(shape)
    return tensor if device.type == "cpu" else tensor.to(device)
