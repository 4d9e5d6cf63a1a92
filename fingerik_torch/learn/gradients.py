"""The hand-derived backpropagation of Sec. 3.2 (eqs 12-25), written out without autograd.

Eqs 23-25 update w <- w + eta delta act, and delta_o (eq. 20) is -dJ/du_l, so the update is plain
gradient descent w <- w - eta dJ/dw with dJ/dw = -delta act. ``paper_gradients`` returns these
dJ/dw; they equal autograd's gradient of J through ``PaperMLP`` and ``CoupledFinger`` to rounding.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..finger import CoupledFinger
from ..kinematics import fingertip
from .mlp import PaperMLP

__all__ = ["paper_gradients"]


@torch.no_grad()
def paper_gradients(net: PaperMLP, finger: CoupledFinger, targets: Tensor) -> dict[str, Tensor]:
    """dJ/dw for every weight of ``net`` by eqs 15-22, J = (e1^2 + e2^2) / 2 (eq. 12).

    Args:
        net: a ``PaperMLP``, single or with B networks.
        finger: the ``CoupledFinger`` the network drives (any ``FingerSpec``; a learnable geometry
            is read at its current value).
        targets: desired fingertips (x_f^d, y_f^d) in metres, ``(..., 2)``; with B networks
            ``(B, ..., 2)``, network b taking ``targets[b]``.

    Returns:
        ``{name: dJ/dw}`` with the names and shapes of ``net.named_parameters()``. For a batch of
        targets the gradient of the sum of J over the batch (over the targets of each network, with
        B networks: network b gets the gradient of its own summed J).
    """
    if not isinstance(net, PaperMLP):
        raise TypeError(f"net must be a PaperMLP, got {type(net).__name__}")
    if not isinstance(finger, CoupledFinger):
        raise TypeError(f"finger must be a CoupledFinger, got {type(finger).__name__}")
    targets = finger.check_targets(net.check_targets(targets))
    h1, h2, u = (net.rows(value) for value in net.hidden(targets))  # (B?, K, M+1), (B?, K, N), (B?, K, 2)
    z = net.rows(targets)  # (B?, K, 2) = (z_1, z_2); z_0 = 1
    u1, u2 = u.unbind(-1)
    theta = torch.stack((u1, u2.square()), dim=-1)  # eq. 11
    lengths, coupling = finger.geometry(theta)
    l1, l2, l3 = lengths.unbind(-1)
    theta1, theta2 = theta.unbind(-1)
    e1, e2 = (z - fingertip(theta, lengths, coupling)).unbind(-1)  # eqs 13-14

    phase2, phase3 = theta1 + theta2, theta1 + (1.0 + coupling) * theta2
    a = -l1 * torch.sin(theta1) - l2 * torch.sin(phase2) - l3 * torch.sin(phase3)  # eq. 16: a_1 + a_2 + a_3
    b = l1 * torch.cos(theta1) + l2 * torch.cos(phase2) + l3 * torch.cos(phase3)  # eq. 17: b_1 + b_2 + b_3
    c = -l2 * torch.sin(phase2) * (2.0 * u2) - l3 * torch.sin(phase3) * (2.0 * (1.0 + coupling) * u2)  # eq. 18
    d = l2 * torch.cos(phase2) * (2.0 * u2) + l3 * torch.cos(phase3) * (2.0 * (1.0 + coupling) * u2)  # eq. 19

    delta_o = torch.stack((e1 * a + e2 * b, e1 * c + e2 * d), dim=-1)  # eq. 20: (B?, K, 2)
    h_k, h_j = h2, h1[..., 1:]  # h_j for j = 1..M: the bias unit h_0 has no incoming weights (no delta_h1,0)
    delta_h2 = (delta_o @ net.w_output) * net.slope_hidden2 * h_k * (1.0 - h_k)  # eq. 21: (B?, K, N)
    delta_h1 = (delta_h2 @ net.w_hidden2[..., 1:]) * net.slope_hidden1 * h_j * (1.0 - h_j)  # eq. 22: (B?, K, M)

    z = torch.cat((torch.ones_like(z[..., :1]), z), dim=-1)  # eq. 6: (B?, K, 3)
    return {  # eqs 23-25 as dJ/dw = -delta act, summed over the K targets
        "w_hidden1": -(delta_h1.mT @ z),  # (B?, M, 3)
        "w_hidden2": -(delta_h2.mT @ h1),  # (B?, N, M+1)
        "w_output": -(delta_o.mT @ h2),  # (B?, 2, N)
    }
