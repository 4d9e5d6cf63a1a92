"""What ``solve_exact``'s latency path on Python floats (``fingerik_torch.solve.exact_scalar``) shares with its
caller, and ``solve_dls``'s few-target planar path too: the most targets it serves (``SCALAR_MAX_TARGETS``) and the
result tensors made from their numbers (``tensor_of``)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["SCALAR_MAX_TARGETS", "tensor_of"]

SCALAR_MAX_TARGETS = 8
_NUMPY_TYPES = {torch.float64: np.float64, torch.float32: np.float32, torch.int32: np.int32, torch.int8: np.int8}


def tensor_of(values: Sequence[float], dtype: torch.dtype, shape: tuple[int, ...], device: torch.device) -> Tensor:
    """A tensor of ``shape`` on ``device`` holding the Python numbers ``values`` (float64/float32/int32/int8; a
    float rounded to float32 once, to nearest).

    On the CPU it shares the memory of one NumPy array, shaped there: ``torch.from_numpy`` of it costs a third of
    ``torch.frombuffer`` and a torch ``view`` (and a tenth of ``torch.tensor`` of a list), which matters on the
    latency paths.
    """
    tensor = torch.from_numpy(np.array(values, dtype=_NUMPY_TYPES[dtype]).reshape(shape))
    return tensor if device.type == "cpu" else tensor.to(device)
