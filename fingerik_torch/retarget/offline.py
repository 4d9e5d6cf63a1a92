"""The schedule of offline retargeting: which frames are solved together, and where each one starts.

Offline (``Retargeter.retarget(causal=False)``) every frame of every sequence is known at once, so each
frame can start near its own answer instead of from the initial joints: frames are solved coarse to
fine. The first level holds every ``COARSE_STRIDE``-th frame of each sequence (frame 0 among them),
started from the initial joints; each following level halves the stride, and its frames (the middles
between the frames solved so far) start from the linear interpolation of the nearest solved frames
before and after them (the nearest one alone after the last solved frame; frames whose keypoints are
not finite are not used). Five levels for the default stride of 16, each one batched solve of the
solver, cut the solver's steps per frame by half or more on smooth recordings.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["COARSE_STRIDE", "interpolate_known", "levels"]

COARSE_STRIDE = 16
"""Frames between the frames of the first (cold-started) level; a power of 2."""


def levels(frames: int, device: torch.device, stride: int = COARSE_STRIDE) -> list[Tensor]:
    """The frame indices ``(k,)`` of each level, coarse to fine: every ``stride``-th frame from 0, then the
    frames halfway between, down to the odd frames; together each of ``range(frames)`` once."""
    index = torch.arange(frames, device=device)
    found = [index[index % stride == 0]]
    while stride > 1:
        half = stride // 2
        found.append(index[index % stride == half])
        stride = half
    return [level for level in found if level.numel()]


def interpolate_known(theta: Tensor, known: Tensor, start: Tensor) -> Tensor:
    """``(S, F, D)`` for every frame the linear interpolation in the frame index of ``theta`` ``(S, F, D)``
    between the nearest frames before and after it where ``known`` ``(S, F)``; the nearest one alone where
    there is one on one side only, ``start`` ``(S, D)`` where there is none (a known frame keeps its value)."""
    count, frames = known.shape
    index = torch.arange(frames, device=known.device).expand(count, frames)
    before = torch.where(known, index, -1).cummax(1).values  # (S, F): the last known frame up to f, -1 if none
    after = torch.where(known, index, frames).flip(1).cummin(1).values.flip(1)  # the first from f, F if none
    has_before, has_after = before >= 0, after < frames
    left = theta.gather(1, before.clamp_min(0)[..., None].expand_as(theta))
    right = theta.gather(1, after.clamp_max(frames - 1)[..., None].expand_as(theta))
    span = (after - before).clamp_min(1).to(theta.dtype)
    fraction = ((index - before).to(theta.dtype) / span)[..., None]
    between = left + fraction * (right - left)
    one_side = torch.where(has_before[..., None], left, right)
    value = torch.where((has_before & has_after)[..., None], between, one_side)
    return torch.where((has_before | has_after)[..., None], value, start[:, None].expand_as(theta))
