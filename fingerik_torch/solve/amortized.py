"""Amortized IK: a small network that maps a fingertip target to (theta1, theta2) in one pass.

The network is trained over the whole reachable annulus with the forward-kinematics loss alone,
abs(fk(net(p)) - p)^2, so it needs no joint labels. Its inductive bias follows the exact structure
of the coupled finger (Kim 2014, eqs 2-3): theta2 depends on abs(p) only, and given theta2 the base angle
is theta1 = atan2(y, x) - arg g(theta2), g(t) = l1 + l2 exp(i t) + l3 exp(i (1 + lambda) t). The
network therefore sees two features of the radius,

    a = sqrt(r_max^2 - abs(p)^2) / D,   b = sqrt(abs(p)^2 - r_min^2) / D,   D = sqrt(r_max^2 - r_min^2),

(a^2 + b^2 = 1; a is the normalized stretch deficit, linear in theta2 near the stretched pose, and b
is linear in theta2* - theta2 near the inner singular circle) and returns one number z:

    theta2 = theta2* * sigmoid(z + logit(s)),  s = atan2(a, b) / (pi / 2),
    theta1 = atan2(y, x) - arg g(theta2).

So theta2 stays in [0, theta2*], the untrained prior theta2 = theta2* * s already has the right
behaviour at both singular circles, and the tip always lies on the target's ray (the only error
is radial). Learning arg g(theta2) as well costs millimetres: it turns by about 1 rad within the
last 1 % of the radius range above r_min. Its guess is refined by ``solve_dls``
(``AmortizedIK.solve``). Weights are saved with the finger spec and the architecture beside them
and checked on load.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .._checks import check_points
from ..finger import CoupledFinger
from ..kinematics import fingertip
from ..models import MODELS_DIR
from ..result import IKResult
from ..spec import FingerSpec, get_spec

__all__ = ["AmortizedIK", "MODELS_DIR", "sample_reachable", "train_amortized"]

FORMAT = "fingerik-torch/amortized-ik"
VERSION = 1
REFINE_DAMPING = 1e-9
_LOGIT_EPS = 1e-6  # keeps logit(a) finite at a = 0 and a = 1


def sample_reachable(
    finger: CoupledFinger,
    shape: Sequence[int],
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    radius: str = "area",
) -> Tensor:
    """Random reachable targets ``(*shape, 2)`` on the finger's device, direction uniform in [-pi, pi).

    ``radius="area"`` draws uniformly over the area of the annulus r_min <= abs(p) <= r_max;
    ``radius="stretch"`` draws the stretch feature a (see the module docstring) uniformly in [0, 1],
    which puts more targets near both singular circles (used for training).
    """
    r_min, r_max = (float(r) for r in finger.reach)
    return _annulus(r_min, r_max, shape, generator, radius).to(device=finger.device, dtype=dtype)


def _annulus(
    r_min: float, r_max: float, shape: Sequence[int], generator: torch.Generator | None, radius: str
) -> Tensor:
    device = generator.device if generator is not None else torch.device("cpu")
    uniform = torch.rand((2, *shape), generator=generator, dtype=torch.float64, device=device)
    if radius == "area":
        squared = r_min**2 + uniform[0] * (r_max**2 - r_min**2)
    elif radius == "stretch":
        squared = r_max**2 - uniform[0] ** 2 * (r_max**2 - r_min**2)
    else:
        raise ValueError(f"radius must be 'area' or 'stretch', got {radius!r}")
    distance = squared.sqrt().clamp(r_min, r_max)
    direction = (2.0 * uniform[1] - 1.0) * math.pi
    return torch.stack((distance * direction.cos(), distance * direction.sin()), dim=-1)


class AmortizedIK(nn.Module):
    """A learned one-pass IK for one coupled finger.

    Args:
        spec: the finger (a ``FingerSpec`` or a preset name) the network is trained for.
        hidden: widths of the tanh hidden layers.
        seed: seeds the initial weights (the global RNG is left as it was).

    ``model(targets)`` maps ``(..., 2)`` targets (any float dtype, the model's device) to
    ``(..., 2)`` angles (theta1, theta2), theta1 in [-pi, pi), theta2 in [0, theta2*]; a target outside
    the annulus gets the angles of the nearest reachable point on its ray, a non-finite one zeros.

    Example:
        >>> model = AmortizedIK.load("index")            # models/amortized_index.pt, no retraining
        >>> result = model.solve(CoupledFinger("index"), targets, refine_steps=2)
    """

    r_min: Tensor  # the finger's constants, ``()`` each: the annulus, theta2*, and its geometry
    r_max: Tensor
    theta2_singular: Tensor
    lengths: Tensor  # (3,)
    coupling: Tensor

    def __init__(self, spec: FingerSpec | str, hidden: Sequence[int] = (32, 32), seed: int = 0) -> None:
        super().__init__()
        self.spec = get_spec(spec)
        self.hidden = tuple(int(width) for width in hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {hidden!r}")
        finger = CoupledFinger(self.spec)
        r_min, r_max = finger.reach
        self.register_buffer("r_min", r_min.detach().clone())
        self.register_buffer("r_max", r_max.detach().clone())
        self.register_buffer("theta2_singular", finger.theta2_singular.detach().clone())
        self.register_buffer("lengths", finger.lengths.detach().clone())
        self.register_buffer("coupling", finger.coupling.detach().clone())
        widths = (2, *self.hidden)
        layers: list[nn.Module] = []
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for width_in, width_out in itertools.pairwise(widths):
                layers += [nn.Linear(width_in, width_out), nn.Tanh()]
            head = nn.Linear(widths[-1], 1)
        self.net = nn.Sequential(*layers, head)
        nn.init.zeros_(head.weight)  # start at the prior theta2 = theta2* * s
        nn.init.zeros_(head.bias)
        self.training_info: dict[str, Any] = {}  # how the weights were trained, as saved with them

    def geometry(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """``(lengths, coupling)`` of the trained-for finger in ``like``'s dtype."""
        return self.lengths.to(like.dtype), self.coupling.to(like.dtype)

    @property
    def architecture(self) -> dict[str, Any]:
        return {"features": "stretch", "outputs": "theta2", "hidden": list(self.hidden), "activation": "tanh"}

    def features(self, targets: Tensor) -> Tensor:
        """``(..., 2)`` = (a, b), the two radius features of the module docstring, in [0, 1]."""
        r_min, r_max = self.r_min.to(targets.dtype), self.r_max.to(targets.dtype)
        squared = (targets * targets).sum(-1)  # (...)
        span = r_max**2 - r_min**2
        stretch = ((r_max**2 - squared).clamp_min(0.0) / span).clamp_max(1.0).sqrt()
        inner = ((squared - r_min**2).clamp_min(0.0) / span).clamp_max(1.0).sqrt()
        return torch.stack((stretch, inner), dim=-1)

    def forward(self, targets: Tensor) -> Tensor:
        """Angles ``(..., 2)`` = (theta1, theta2) for targets ``(..., 2)`` in metres."""
        _check_targets(targets, self.r_max.device)
        finite = targets.isfinite().all(-1, keepdim=True)  # (..., 1)
        targets = torch.where(finite, targets, torch.zeros_like(targets))
        features = self.features(targets)
        weights = next(self.net.parameters())
        z = self.net(features.to(weights.dtype)).to(targets.dtype)[..., 0]  # (...) theta2 logit
        fraction = (torch.atan2(features[..., 0], features[..., 1]) / (0.5 * math.pi)).clamp(_LOGIT_EPS, 1 - _LOGIT_EPS)
        prior = torch.log(fraction) - torch.log1p(-fraction)  # logit(s)
        theta2 = self.theta2_singular.to(targets.dtype) * torch.sigmoid(z + prior)
        g = fingertip(torch.stack((torch.zeros_like(theta2), theta2), -1), *self.geometry(targets))  # (..., 2)
        theta1 = torch.atan2(targets[..., 1], targets[..., 0]) - torch.atan2(g[..., 1], g[..., 0])
        theta1 = torch.remainder(theta1 + math.pi, 2 * math.pi) - math.pi  # into [-pi, pi)
        return torch.where(finite, torch.stack((theta1, theta2), dim=-1), torch.zeros_like(targets))

    def fingertip_error(self, targets: Tensor) -> Tensor:
        """``(...)`` distance in metres between ``fk(model(targets))`` and the targets."""
        finger = CoupledFinger(self.spec, dtype=targets.dtype).to(targets.device)
        return torch.linalg.vector_norm(finger(self(targets)) - targets, dim=-1)

    def solve(self, finger: CoupledFinger, targets: Tensor, refine_steps: int = 2, **dls_options: Any) -> IKResult:
        """The network's guess refined by ``refine_steps`` iterations of ``solve_dls``, as an ``IKResult``.

        ``finger`` must have the geometry the network was trained for; ``dls_options`` go to
        ``solve_dls`` (e.g. ``tolerance``, ``strict``, ``damping``). The guess lies well inside the
        basin of the solution, so the initial damping defaults to 1e-9 (close to Gauss-Newton): two
        steps then reach 1e-9 m, against three to four with solve_dls' default damping.
        ``refine_steps=0`` reports the raw guess.
        """
        self.check_finger(finger)
        if refine_steps < 0:
            raise ValueError(f"refine_steps must be >= 0, got {refine_steps}")
        from .dls import solve_dls  # lazy: dls is only needed to refine

        targets = finger.check_targets(targets)
        with torch.no_grad():
            initial = self(targets)
        options = {"damping": REFINE_DAMPING, **dls_options}
        return solve_dls(finger, targets, initial=initial, max_iterations=refine_steps, **options)

    def check_finger(self, finger: object) -> None:
        """Raise ``ValueError`` unless ``finger`` is a ``CoupledFinger`` with this model's geometry."""
        if not isinstance(finger, CoupledFinger):
            raise ValueError(f"AmortizedIK serves one CoupledFinger, got {type(finger).__name__}")
        lengths = tuple(float(v) for v in finger.lengths.detach().cpu())
        coupling = float(finger.coupling.detach().cpu())
        if not (
            all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(lengths, self.spec.lengths, strict=True))
            and math.isclose(coupling, self.spec.coupling, rel_tol=1e-6)
        ):
            raise ValueError(
                f"AmortizedIK was trained for {self.spec} but the finger has lengths {lengths} and coupling "
                f"{coupling}; train a model for it with scripts/train_amortized.py"
            )

    # files --------------------------------------------------------------------------------------
    def save(self, path: str | Path, training: dict[str, Any] | None = None) -> Path:
        """Write the weights with the finger spec and the architecture (``torch.save`` of a dict)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        spec = self.spec
        payload = {
            "format": FORMAT,
            "version": VERSION,
            "spec": {
                "name": spec.name,
                "lengths": list(spec.lengths),
                "coupling": spec.coupling,
                "limits": None if spec.limits is None else [list(pair) for pair in spec.limits],
            },
            "architecture": self.architecture,
            "state_dict": {key: value.detach().cpu().clone() for key, value in self.net.state_dict().items()},
            "training": dict(training or {}),
        }
        torch.save(payload, path)
        return path

    @classmethod
    def load(cls, source: str | Path | FingerSpec, map_location: str | torch.device = "cpu") -> AmortizedIK:
        """Load a saved model without retraining.

        ``source`` is a file path, or a preset name / ``FingerSpec`` meaning ``models/amortized_<name>.pt``,
        whose stored spec must then equal that finger.

        Raises:
            FileNotFoundError: no such file.
            ValueError: the file is corrupt, not an AmortizedIK file, or does not match ``source``'s finger.
        """
        expected, path = _resolve(source)
        if not path.is_file():
            raise FileNotFoundError(f"no AmortizedIK weights at {path}; train them with scripts/train_amortized.py")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # pickle, zip and tensor errors of a damaged file
            raise ValueError(f"{path} is not a readable AmortizedIK weights file: {error}") from error
        model = cls._from_payload(payload, path)
        if expected is not None and model.spec != expected:
            raise ValueError(f"{path} holds a model for {model.spec}, expected {expected}")
        return model.to(map_location)

    @classmethod
    def _from_payload(cls, payload: object, path: Path) -> AmortizedIK:
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise ValueError(f"{path} is not an AmortizedIK weights file (no format {FORMAT!r})")
        if payload.get("version") != VERSION:
            raise ValueError(f"{path} has AmortizedIK format version {payload.get('version')!r}, expected {VERSION}")
        try:
            stored = payload["spec"]
            limits = stored["limits"]
            spec = FingerSpec(
                stored["name"], tuple(stored["lengths"]), stored["coupling"], None if limits is None else limits
            )
            architecture = payload["architecture"]
            if {key: architecture.get(key) for key in ("features", "outputs", "activation")} != {
                "features": "stretch",
                "outputs": "theta2",
                "activation": "tanh",
            }:
                raise ValueError(f"unsupported architecture {architecture!r}")
            model = cls(spec, hidden=architecture["hidden"])
            state = payload["state_dict"]
            if not all(isinstance(value, Tensor) and bool(value.isfinite().all()) for value in state.values()):
                raise ValueError("weights must be finite tensors")
            model.net.load_state_dict(state)
        except (KeyError, TypeError, AttributeError, RuntimeError, ValueError) as error:
            raise ValueError(f"{path} is a damaged or mismatched AmortizedIK file: {error}") from error
        model.training_info = dict(payload.get("training") or {})
        return model


def _resolve(source: str | Path | FingerSpec) -> tuple[FingerSpec | None, Path]:
    if isinstance(source, FingerSpec):
        return source, MODELS_DIR / f"amortized_{source.name}.pt"
    path = Path(source)
    if isinstance(source, str) and not path.suffix and len(path.parts) == 1:
        spec = get_spec(source)
        return spec, MODELS_DIR / f"amortized_{spec.name}.pt"
    return None, path


def _check_targets(targets: object, device: torch.device) -> None:
    check_points(targets, "targets", (2,), "(x, y) in metres", device)


def train_amortized(
    model: AmortizedIK,
    steps: int = 3000,
    batch_size: int = 4096,
    learning_rate: float = 3e-3,
    seed: int = 0,
    log_every: int = 0,
) -> list[float]:
    """Self-supervised training with the FK loss alone: mean abs(fk(model(p)) - p)^2 in mm^2.

    Each step draws fresh reachable targets (half area-uniform, half uniform in the stretch
    feature, to cover both singular circles) from a generator seeded with ``seed``; Adam with a
    cosine learning-rate decay. Deterministic for a seed on a given machine.

    Returns:
        The loss of every step.
    """
    if steps < 1 or batch_size < 2:
        raise ValueError(f"need steps >= 1 and batch_size >= 2, got {steps} and {batch_size}")
    device = model.r_max.device
    finger = CoupledFinger(model.spec).to(device)
    generator = torch.Generator(device=device).manual_seed(seed)
    r_min, r_max = float(model.r_min), float(model.r_max)
    torch.manual_seed(seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=steps)
    losses = []
    half = batch_size // 2
    for step in range(steps):
        targets = torch.cat(
            (
                _annulus(r_min, r_max, (half,), generator, "area"),
                _annulus(r_min, r_max, (batch_size - half,), generator, "stretch"),
            )
        ).to(device)
        loss = ((finger(model(targets)) - targets) / 1e-3).square().sum(-1).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        losses.append(loss.item())
        if log_every and (step % log_every == 0 or step == steps - 1):
            print(f"step {step:6d}  loss {losses[-1]:.3e} mm^2", flush=True)
    return losses
