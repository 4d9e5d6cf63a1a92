"""The trace recorder of ``solve_online``: one row per iteration (Figs 4-11), kept as few tensors."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["TraceRecorder"]


class TraceRecorder:
    """Collects per-iteration columns (tensors of fixed shapes) and stacks them at the end.

    Rows are stacked into a block every ``block`` iterations, so that a long run holds a few large
    tensors instead of one small tensor per column and iteration. ``enabled=False`` records nothing.
    """

    def __init__(self, enabled: bool, block: int = 1024) -> None:
        self.enabled, self.block = enabled, block
        self.rows: list[tuple[Tensor, ...]] = []
        self.blocks: list[tuple[Tensor, ...]] = []

    def record(self, *columns: Tensor) -> None:
        """One iteration's columns; they must not be modified in place afterwards."""
        if self.enabled:
            self.rows.append(columns)
            if len(self.rows) == self.block:
                self._stack_rows()

    def _stack_rows(self) -> None:
        self.blocks.append(tuple(torch.stack(column) for column in zip(*self.rows, strict=True)))
        self.rows = []

    def columns(self, length: int, like: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        """The first ``length`` rows of every column, ``(length, *shape)``; ``like`` gives each column's
        shape and dtype for an empty trace."""
        if self.rows:
            self._stack_rows()
        if not self.blocks:
            return tuple(one.new_empty(0, *one.shape) for one in like)
        return tuple(torch.cat(column)[:length] for column in zip(*self.blocks, strict=True))
