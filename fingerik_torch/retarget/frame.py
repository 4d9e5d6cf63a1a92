"""The operator frame: hand keypoints seen from the wrist, the frame that dex-retargeting's configs expect.

MediaPipe world landmarks (21 per frame, metres, any camera pose) become keypoints with the wrist at the
origin in a wrist frame fitted to the wrist (0), the index MCP (5) and the middle MCP (9), turned into
the operator's axes. For a right hand: x palmar (the palm faces +x, fingers flex towards +x),
y radial (index and thumb at +y), z distal (along the fingers); for a left hand x palmar, y ulnar,
z distal (the mirror image, so that a left robot hand is the mirror of a right one).

The wrist frame (dex-retargeting's ``estimate_frame_from_hand_points``): u runs from the middle MCP to
the wrist, n is the normal of the plane of the three points with the sign that makes w = u x n point
from the middle MCP towards the index MCP. For three points that plane is exact, so n is the
normalized cross product (middle MCP - wrist) x (index MCP - wrist), the singular vector of dex's SVD.
A point's wrist-frame coordinates (a, b, c) along (u, n, w) then map to the operator frame as
(-b, c, -a) for a right hand and (b, -c, -a) for a left hand (dex's ``OPERATOR2MANO_RIGHT`` and
``OPERATOR2MANO_LEFT``).
"""

from __future__ import annotations

import math
import warnings
from typing import overload

import numpy as np
import torch
from torch import Tensor

from .._checks import SUPPORTED_DTYPES

__all__ = ["HANDS", "NUM_KEYPOINTS", "WRIST_TO_OPERATOR", "check_hand_side", "hand_side", "to_operator_frame"]

NUM_KEYPOINTS = 21
"""MediaPipe's hand landmarks: 0 wrist, 1-4 thumb CMC/MCP/IP/tip, 5-8 index MCP/PIP/DIP/tip, 9-12
middle, 13-16 ring, 17-20 little."""
WRIST, INDEX_MCP, MIDDLE_MCP = 0, 5, 9
THUMB_MCP, LITTLE_MCP = 2, 17
HANDS = ("right", "left")

WRIST_TO_OPERATOR = {
    "right": ((0.0, 0.0, -1.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "left": ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)),
}
"""Rows: the operator-frame images of the wrist frame's u, n, w (``operator = (a, b, c) @ M``)."""

MILLIMETRE_SUSPECT = 1.0
"""Wrist to middle MCP is about 0.1 m in a human hand; a median above this many "metres" is millimetres."""


def _check_landmarks(landmarks: object) -> Tensor:
    if isinstance(landmarks, np.ndarray):
        if landmarks.dtype.kind != "f":
            raise TypeError(f"landmarks must be a floating-point array (float32 or float64), got {landmarks.dtype}")
        landmarks = torch.from_numpy(landmarks)
    if not isinstance(landmarks, Tensor):
        raise TypeError(
            f"landmarks must be a torch.Tensor or numpy array of shape (..., 21, 3), got {type(landmarks).__name__}"
        )
    if landmarks.dtype not in SUPPORTED_DTYPES:
        raise TypeError(f"landmarks must be float32 or float64, got {landmarks.dtype}")
    if landmarks.dim() < 2 or tuple(landmarks.shape[-2:]) != (NUM_KEYPOINTS, 3):
        raise ValueError(
            f"landmarks must have shape (..., 21, 3) = the 21 MediaPipe hand landmarks (x, y, z) in metres, "
            f"got {tuple(landmarks.shape)}"
        )
    return landmarks


def _check_hand(hand: object) -> str:
    if hand not in HANDS:
        raise ValueError(f"hand must be 'right' or 'left', got {hand!r}")
    return hand


def _warn_if_millimetres(relative: Tensor, what: str) -> None:
    """Warn when the wrist to middle MCP distance (median over the finite frames) is metres long."""
    reach = torch.linalg.vector_norm(relative.detach()[..., MIDDLE_MCP, :], dim=-1).flatten()
    reach = reach[torch.isfinite(reach)]
    if reach.numel() and float(reach.median()) > MILLIMETRE_SUSPECT:
        warnings.warn(
            f"{what}: the wrist is {float(reach.median()):.4g} from the middle finger's MCP (median over the "
            "frames), about 0.1 in metres: were the keypoints given in millimetres? Expected metres "
            "(divide by 1000)",
            stacklevel=3,
        )


@overload
def to_operator_frame(landmarks: Tensor, hand: str = "right") -> Tensor: ...
@overload
def to_operator_frame(landmarks: np.ndarray, hand: str = "right") -> np.ndarray: ...
def to_operator_frame(landmarks: Tensor | np.ndarray, hand: str = "right") -> Tensor | np.ndarray:
    """MediaPipe world landmarks ``(..., 21, 3)`` to keypoints in the operator frame (module docstring).

    The result does not change under any rotation and translation of the input. A frame with a non-finite
    wrist, index MCP or middle MCP (a dropped detection), or with the three on one line, comes out all NaN;
    another non-finite landmark stays NaN and the rest of its frame is transformed (``Retargeter`` holds
    the previous solution on a frame with any NaN and marks it INVALID).

    Args:
        landmarks: ``(..., 21, 3)`` float32 or float64, metres; a numpy array gives a numpy array back.
        hand: ``"right"`` or ``"left"``, the hand the landmarks are of.

    Returns:
        ``(..., 21, 3)`` in the input's type and dtype, metres, the wrist at the origin.

    Raises:
        TypeError: not a tensor or array, or not float32 / float64.
        ValueError: a shape other than ``(..., 21, 3)``, or ``hand`` not "right" / "left".

    Warns:
        UserWarning: the landmarks look like millimetres (the wrist is metres from the middle MCP).
    """
    as_numpy = isinstance(landmarks, np.ndarray)
    points = _check_landmarks(landmarks)
    mapping = torch.tensor(WRIST_TO_OPERATOR[_check_hand(hand)], dtype=points.dtype, device=points.device)
    relative = points - points[..., WRIST : WRIST + 1, :]
    _warn_if_millimetres(relative, "to_operator_frame")
    index, middle = relative[..., INDEX_MCP, :], relative[..., MIDDLE_MCP, :]
    u = -middle / torch.linalg.vector_norm(middle, dim=-1, keepdim=True)
    normal = torch.linalg.cross(middle, index)
    length = torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    n = normal / length
    w = torch.linalg.cross(u, n)
    wrist_frame = torch.stack((u, n, w), dim=-1)  # (..., 3, 3), columns u, n, w
    operator = relative @ wrist_frame @ mapping
    scale = torch.linalg.vector_norm(middle, dim=-1, keepdim=True) * torch.linalg.vector_norm(
        index, dim=-1, keepdim=True
    )
    degenerate = ~(length > math.sqrt(torch.finfo(points.dtype).eps) * scale)  # NaN, zero or collinear
    operator = operator.masked_fill(degenerate[..., None], math.nan)
    return operator.numpy() if as_numpy else operator


def hand_side(keypoints: Tensor) -> Tensor:
    """Which hand operator-frame keypoints ``(..., 21, 3)`` look like: ``(...)`` +1 right, -1 left, 0 unknown.

    In the right operator frame the thumb's MCP lies on the radial side (+y) of the little finger's MCP,
    in the left one on the other side (-y); a frame where the two are within 1 cm across y (or NaN) gives
    0. It tells which ``hand=`` the keypoints were transformed with.
    """
    across = keypoints[..., THUMB_MCP, 1] - keypoints[..., LITTLE_MCP, 1]
    side = torch.sign(across)
    return torch.where(across.abs() > 0.01, side, torch.zeros_like(side))


def check_hand_side(keypoints: Tensor, hand: str) -> None:
    """Warn when most frames of operator-frame ``keypoints`` ``(..., 21, 3)`` are of the other hand than ``hand``
    ("right" / "left", the robot hand's side): a left-hand config given right-hand data, or keypoints made
    with the other ``to_operator_frame(..., hand=)``. Frames ``hand_side`` cannot tell are not counted."""
    side = hand_side(keypoints.detach()).flatten()
    expected = 1.0 if _check_hand(hand) == "right" else -1.0
    known = side != 0
    if not bool(known.any()):
        return
    other = float((side[known] == -expected).double().mean())
    if other > 0.5:
        data = "left" if expected > 0 else "right"
        warnings.warn(
            f"the robot hand is a {hand} hand but {other:.0%} of the frames look like a {data} hand in the "
            f"operator frame (the thumb on the other side): use a {data}-hand config, or transform the "
            f"landmarks with to_operator_frame(landmarks, hand={hand!r}) if they are of a {hand} hand",
            stacklevel=3,
        )
