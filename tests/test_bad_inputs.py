"""The table of bad inputs: every row runs a public entry point and states the error or status it must get.

A row is ``(run, expected)``: ``run(tmp_path)`` calls the entry point; ``expected`` is ``Raises(type, regex)``
or a check of the returned value. Rows that need CUDA are marked ``cuda`` and skipped without a GPU.
The README's "Bad inputs" table lists the same rows.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from fingerik_torch import INDEX, CoupledFinger, PlanarHand, Status, solve_dls, solve_exact
from fingerik_torch.learn.adaptive_lr import AdaptiveLR
from fingerik_torch.learn.mlp import PaperMLP
from fingerik_torch.models import model_path
from fingerik_torch.retarget import Retargeter, to_operator_frame
from fingerik_torch.solve.amortized import AmortizedIK, sample_reachable
from fingerik_torch.urdf import URDFWarning, load_hand, load_urdf

F64 = torch.float64
NAN, INF = math.nan, math.inf
BIG_BATCH = 3_000_000  # float32 targets: 24 MB in, about 100 MB of results out
BIG_BATCH_EXTRA_BYTES = 32 * 2**20  # chunked: about 4 MiB above inputs and outputs (unchunked: several 100 MB)


@dataclass(frozen=True)
class Raises:
    error: type[BaseException]
    match: str


def _finger() -> CoupledFinger:
    return CoupledFinger(INDEX)


def _reachable(count: int = 3, dtype: torch.dtype = F64) -> torch.Tensor:
    return sample_reachable(_finger(), (count,), torch.Generator().manual_seed(6), dtype=dtype)


def _with_bad_rows(*rows: tuple[float, float]) -> torch.Tensor:
    """Two reachable targets, then the given rows."""
    return torch.cat((_reachable(2), torch.tensor(rows, dtype=F64)))


# checks of returned values -----------------------------------------------------------------------
def _invalid_rows_flagged(bad: int):
    """The last ``bad`` targets INVALID with theta = 0 and error = inf; the others SOLVED; no NaN anywhere."""

    def check(result) -> None:
        expected = torch.tensor([Status.SOLVED] * (len(result.status) - bad) + [Status.INVALID] * bad)
        assert result.status.tolist() == expected.tolist()
        for name in ("theta", "joints"):
            assert not bool(getattr(result, name).isnan().any()), name
        assert bool((result.theta[-bad:] == 0).all())
        assert bool(torch.isinf(result.error[-bad:]).all()) and bool(result.error[:-bad].isfinite().all())

    return check


def _nan_stays_in_its_row(out: torch.Tensor) -> None:
    """FK of a non-finite angle is NaN in that row only (IEEE propagation, like torch.sin); finite rows stay finite."""
    assert bool(out[0].isfinite().all()) and bool(out[1].isnan().all())


def _empty(shape: tuple[int, ...]):
    def check(out) -> None:
        if isinstance(out, torch.Tensor):
            assert tuple(out.shape) == shape
        else:
            assert tuple(out.theta.shape) == (*shape, 2) and tuple(out.status.shape) == shape
            assert tuple(out.joints.shape) == (*shape, 3) and out.counts()["SOLVED"] == 0

    return check


def _solved_in(dtype: torch.dtype):
    def check(result) -> None:
        assert result.theta.dtype == dtype and bool(result.solved.all())

    return check


def _fk_follows_input_dtype(pair) -> None:
    """A float64 finger serves float32 angles in float32, agreeing with float64 to float32 rounding."""
    tip32, tip64 = pair
    assert tip32.dtype == torch.float32
    torch.testing.assert_close(tip32.double(), tip64, rtol=0, atol=1e-7)


def _all_solved(result) -> None:
    assert bool(result.solved.all()) and not bool(result.theta.isnan().any())


def _same_results(pair) -> None:
    """Chunks of 7 give the answer of one chunk: equal statuses and iterations, theta to an ulp or two (a
    chunk whose length is no multiple of the SIMD width takes the scalar sin/cos for its tail)."""
    chunked, whole = pair
    for name in ("iterations", "status"):
        assert torch.equal(getattr(chunked, name), getattr(whole, name)), name
    for name in ("theta", "joints"):
        torch.testing.assert_close(getattr(chunked, name), getattr(whole, name), rtol=0, atol=1e-14)


def _hand_rows_flagged(result) -> None:
    assert result.status.tolist() == [[Status.SOLVED] * 4, [Status.INVALID] * 4]
    assert not bool(result.theta.isnan().any())


def _is_false(reachable: torch.Tensor) -> None:
    assert reachable.tolist() == [True, True, False, False]


# entry points run on bad input ------------------------------------------------------------------
def _fk_rows(theta2: float):
    return lambda _: _finger()(torch.tensor([[0.1, 0.5], [0.1, theta2]], dtype=F64))


def _mixed_dtype_fk(_):
    theta = torch.tensor([[0.3, 0.8], [-1.0, 2.0]], dtype=F64)
    return _finger()(theta.float()), _finger()(theta)


def _big_batch(_):
    """``solve_exact`` on 3e6 float32 targets: chunked, so the memory above inputs and outputs stays small."""
    from torch.profiler import ProfilerActivity, profile

    finger = _finger()
    targets = sample_reachable(finger, (BIG_BATCH,), torch.Generator().manual_seed(6), dtype=torch.float32)
    solve_exact(finger, targets[:10])  # the table is built (and cached) before the measurement
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # chunks in this thread: the profiler sees no allocations of worker threads
    try:
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as profiler:
            result = solve_exact(finger, targets)
    finally:
        torch.set_num_threads(threads)
    events = sorted(
        (e for e in profiler.profiler.kineto_results.events() if e.name() == "[memory]"), key=lambda e: e.start_ns()
    )
    assert events, "the profiler recorded no allocations"
    current = peak = 0
    for event in events:
        current += event.nbytes()
        peak = max(peak, current)
    assert peak - current <= BIG_BATCH_EXTRA_BYTES, f"{(peak - current) / 2**20:.2f} MiB above the outputs"
    return result


def _chunked(_):
    targets = _reachable(1000)
    return solve_exact(_finger(), targets, chunk_size=7), solve_exact(_finger(), targets)


_RETARGET_CONFIG = """\
retargeting:
  type: vector
  urdf_path: hand16.urdf
  target_origin_link_names: [palm, palm]
  target_task_link_names: [thumb_tip, ring_tip]
  target_link_human_indices: [[0, 0], [4, 16]]
"""


def _write(tmp_path: Path, text: str | bytes, name: str) -> Path:
    path = tmp_path / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def _urdf_without_mimic(tmp_path: Path) -> Path:
    text = model_path("index.urdf").read_text()
    stripped = re.sub(r"\s*<mimic[^>]*/>", "", text)
    assert stripped != text
    return _write(tmp_path, stripped, "no_mimic.urdf")


def _index_urdf(tmp_path: Path, old: str, new: str, name: str, encoding: str = "utf-8") -> Path:
    text = model_path("index.urdf").read_text()
    assert old in text
    return _write(tmp_path, text.replace(old, new).encode(encoding), name)


def _loads_as_index(tree) -> None:
    assert tree.joint_names == ("index_mcp", "index_pip")


def _warns_once(run):
    """``run(tmp_path)`` under a check that it warns exactly once (a ``URDFWarning``): (its result, the message)."""

    def call(tmp_path: Path):
        with pytest.warns(URDFWarning) as caught:
            result = run(tmp_path)
        assert len(caught) == 1, [str(item.message) for item in caught]
        return result, str(caught[0].message)

    return call


def _index_loads_naming(named: str):
    """The index finger loaded as if the ignored element were absent; the warning names the file and it."""

    def check(pair) -> None:
        tree, message = pair
        assert tree.joint_names == ("index_mcp", "index_pip") and named in message and ".urdf: ignored" in message
        q = torch.tensor([0.3, 0.7], dtype=F64)
        torch.testing.assert_close(tree(q), load_hand("index")(q), rtol=0, atol=0)

    return check


def _mimic_chain_urdf(tmp_path: Path, first: str, second: str) -> Path:
    """The index finger with a third joint after the DIP joint mimicking it: a chain of two mimics."""
    dip = '<mimic joint="index_pip" multiplier="0.6175" offset="0" />'
    text = model_path("index.urdf").read_text().replace(dip, dip.replace("0.6175", first))
    extra = (
        '<link name="index_nail" /><joint name="index_nail_joint" type="continuous"><parent link="index_tip" />'
        f'<child link="index_nail" /><axis xyz="0 0 1" /><mimic joint="index_dip" multiplier="{second}" /></joint>'
    )
    return _write(tmp_path, text.replace("</robot>", extra + "</robot>"), "chain.urdf")


def _stepped_optimizer() -> tuple[PaperMLP, dict]:
    """A ``PaperMLP`` and the state dict of an ``AdaptiveLR`` after one step on it."""
    net = PaperMLP(generator=torch.Generator().manual_seed(0))
    optimizer = AdaptiveLR(net.parameters())
    optimizer.step(_closure(net, optimizer))
    return net, optimizer.state_dict()


def _closure(net: PaperMLP, optimizer: AdaptiveLR):
    """The closure of one online step towards a fixed target: (loss of eq. 12, errors)."""
    target = torch.tensor([0.05, 0.05], dtype=F64)

    def closure():
        optimizer.zero_grad()
        errors = target - _finger()(net(target))
        loss = 0.5 * errors.square().sum()
        loss.backward()
        return loss, errors

    return closure


def _load_garbled_state(edit):
    """Load an ``AdaptiveLR`` state dict after ``edit(state_dict)``, then take one step."""

    def run(_):
        net, state_dict = _stepped_optimizer()
        edit(state_dict)
        optimizer = AdaptiveLR(net.parameters())
        optimizer.load_state_dict(state_dict)
        optimizer.step(_closure(net, optimizer))  # reaching here without an error is the failure
        return optimizer

    return run


def _cli_exit(*argv: str):
    """Run ``fingerik`` with ``argv``: its exit status and the lines it wrote on stderr."""
    import contextlib
    import io

    from fingerik_torch.cli import main

    def run(tmp_path: Path) -> tuple[object, list[str]]:
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr), pytest.raises(SystemExit) as exit_:
            main([argv[0], "--out", str(tmp_path), *argv[1:]])
        return exit_.value.code, stderr.getvalue().strip().splitlines()

    return run


def _one_line_usage_error(result) -> None:
    code, lines = result
    assert code == 2 and len(lines) == 1 and "2**64" in lines[0], lines


def _stepped_two_networks(seed: int):
    """``AdaptiveLR`` over two networks with xi keys ``seed``, ``seed + 1``, after ten steps."""

    def run(_):
        net = PaperMLP(num_networks=2, generator=torch.Generator().manual_seed(0))
        optimizer = AdaptiveLR(net.parameters(), num_networks=2, seed=seed)
        target = torch.tensor([0.05, 0.05], dtype=F64).expand(2, 2)
        for _ in range(10):
            optimizer.zero_grad()
            errors = target - _finger()(net(target))
            (0.5 * errors.square().sum()).backward()
            optimizer.step(errors=errors)
        return optimizer

    return run


def _rates_set_and_finite(optimizer) -> None:
    rates = optimizer.param_groups[0]["lr"]
    assert bool((rates > 0).all()) and bool(rates.isfinite().all()), rates


def _zero_then_nonzero_errors(_):
    """First errors all zero (eq. 27 would give eta(0) = 0 for good), then 2 cm."""
    weight = torch.nn.Parameter(torch.zeros(2, dtype=F64))
    optimizer = AdaptiveLR([weight])
    for errors in (torch.zeros(2, dtype=F64), torch.tensor([0.02, -0.01], dtype=F64)):
        weight.grad = -errors
        optimizer.step(errors=errors)
    return optimizer


def _eta0_from_first_nonzero(optimizer) -> None:
    assert float(optimizer.param_groups[0]["lr"]) == -0.02 * math.log10(0.0015)


def _one_non_finite_step(bad: float):
    def run(_):
        net = PaperMLP(generator=torch.Generator().manual_seed(0))
        optimizer = AdaptiveLR(net.parameters())
        closure = _closure(net, optimizer)
        optimizer.step(closure)
        rate, weights = optimizer.param_groups[0]["lr"].clone(), [p.detach().clone() for p in net.parameters()]
        optimizer.zero_grad()
        optimizer.step(errors=torch.tensor([bad, 0.01], dtype=F64))  # one poisoned evaluation
        assert torch.equal(optimizer.param_groups[0]["lr"], rate)
        assert all(torch.equal(p, w) for p, w in zip(net.parameters(), weights, strict=True))
        for _ in range(5):
            optimizer.step(closure)
        return optimizer

    return run


def _derivative(kind: str, solver: str):
    """A derivative of solved joints that is refused: ``jacfwd``, ``jacrev`` of ``jacrev``, or backward
    through a gradient taken with ``create_graph=True`` (with respect to the targets)."""

    def run(_):
        finger = _finger()
        solve = solve_exact if solver == "exact" else solve_dls
        point = finger(torch.tensor([0.3, 0.8], dtype=F64))
        theta = lambda p: solve(finger, p).theta  # noqa: E731
        if kind == "jacfwd":
            return torch.func.jacfwd(theta)(point)
        if kind == "jacrev2":
            return torch.func.jacrev(torch.func.jacrev(theta))(point)
        if kind == "hessian":
            return torch.func.hessian(lambda p: theta(p).sum())(point)
        targets = point.clone().requires_grad_()
        (gradient,) = torch.autograd.grad(theta(targets).sum(), targets, create_graph=True)
        gradient.sum().backward()
        return gradient

    return run


def _solved_from_nan_initial(_):
    targets = _reachable(200)
    return solve_dls(_finger(), targets, initial=torch.full_like(targets, NAN)), solve_dls(_finger(), targets)


def _default_guess_used(pair) -> None:
    with_nan, plain = pair
    assert bool(with_nan.solved.all()) and torch.equal(with_nan.theta, plain.theta)


def _hand_targets(nan_tip: bool = False) -> torch.Tensor:
    hand = load_hand("coupled_hand")
    targets = hand(hand.limits.mean(-1).expand(3, -1))
    if nan_tip:
        targets[1, 2, 0] = NAN
    return targets


def _hand_nan_tip_flagged(result) -> None:
    assert result.status.tolist() == [Status.SOLVED, Status.INVALID, Status.SOLVED]
    assert not bool(result.theta.isnan().any()) and math.isinf(result.error[1]) and math.isinf(result.tip_error[1, 2])


def _cli_solve(content: bytes, name: str, model: str = "index"):
    """``fingerik solve`` on a file holding ``content``: its exit status and the lines on stderr."""

    def run(tmp_path: Path) -> tuple[object, list[str]]:
        path = _write(tmp_path, content, name)
        return _cli_exit("solve", model, str(path), "--quiet")(tmp_path / "out")

    return run


def _one_line_naming(name: str):
    def check(result) -> None:
        code, lines = result
        assert code == 2 and len(lines) == 1 and lines[0].startswith("fingerik: error: ") and name in lines[0], lines

    return check


def _gradient_at_bounds(case: str):
    """d theta / d p ``(D, *target)`` of a SOLVED target with joints at their limits, and the held joints:
    ``"locked"``, a finger whose theta2 has lower = upper = 0.8; ``"resting"``, coupled_hand with the ring
    finger on its lower limit (0) and the little finger on its upper one (1.47)."""

    def run(_):
        if case == "locked":
            from fingerik_torch import FingerSpec

            spec = FingerSpec("locked", (0.045, 0.028, 0.02), 0.7, limits=((-1.0, 1.0), (0.8, 0.8)))
            finger = CoupledFinger(spec)
            targets = finger(torch.tensor([0.3, 0.8], dtype=F64))
            return torch.func.jacrev(lambda p: solve_dls(finger, p).theta)(targets), [1]
        model = load_hand("coupled_hand")
        lower, upper = model.limits.T
        joints = lower + 0.4 * (upper - lower)
        joints[2], joints[3] = lower[2], upper[3]
        return torch.func.jacrev(lambda p: solve_dls(model, p).theta)(model(joints)), [2, 3]

    return run


def _held_joints_get_zero(result) -> None:
    """The held joints' rows are 0 (one-sided where a joint rests on its limit); the free joints' are not."""
    jacobian, held = result
    free = [j for j in range(jacobian.shape[0]) if j not in held]
    assert bool(jacobian.isfinite().all()) and bool((jacobian[held] == 0).all())
    assert bool((jacobian[free].flatten(1) != 0).any(-1).all())


def _refused_group_not_added(_):
    net = PaperMLP(generator=torch.Generator().manual_seed(0))
    optimizer = AdaptiveLR([net.w_hidden1])
    with pytest.raises(ValueError, match="Invalid beta value: 7"):
        optimizer.add_param_group({"params": [net.w_hidden2, net.w_output], "beta": 7.0})
    optimizer.step(_closure(net, optimizer))  # the later steps work
    return optimizer


def _one_group(optimizer) -> None:
    assert len(optimizer.param_groups) == 1
    _rates_set_and_finite(optimizer)


def _step_refused_by_a_later_group(_):
    """A group added after a step, of 3 networks, refuses this step's errors: the first group must not move."""
    net = PaperMLP(generator=torch.Generator().manual_seed(0))
    optimizer = AdaptiveLR(net.parameters())
    closure = _closure(net, optimizer)
    optimizer.step(closure)
    before = [p.detach().clone() for p in net.parameters()], optimizer.param_groups[0]["lr"].clone()
    optimizer.add_param_group({"params": [torch.nn.Parameter(torch.zeros(3, 2, dtype=F64))], "num_networks": 3})
    with pytest.raises(ValueError, match=r"with num_networks=3 errors must have shape \(3, \.\.\., K\)"):
        optimizer.step(closure)
    return before, [p.detach().clone() for p in net.parameters()], optimizer.param_groups[0]["lr"]


def _nothing_moved(result) -> None:
    (weights, rate), after, rate_after = result
    assert all(torch.equal(a, b) for a, b in zip(weights, after, strict=True)) and torch.equal(rate, rate_after)


def _online(finger_of, **options):
    def run(_):
        from fingerik_torch import solve_online

        return solve_online(finger_of(), torch.tensor([[0.05, 0.05]], dtype=F64), max_iterations=5, **options)

    return run


def _cuda_row(run, expected, row_id):
    return pytest.param(
        run,
        expected,
        id=row_id,
        marks=(pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")),
    )


SHAPE = r"must have shape \(\.\.\., 2\)"
ROWS = [
    # non-finite targets: a per-target status, never a NaN
    pytest.param(
        lambda _: solve_exact(_finger(), _with_bad_rows((NAN, 0.05))), _invalid_rows_flagged(1), id="exact-nan"
    ),
    pytest.param(
        lambda _: solve_exact(_finger(), _with_bad_rows((INF, 0.0), (0.0, -INF))),
        _invalid_rows_flagged(2),
        id="exact-inf",
    ),
    pytest.param(
        lambda _: solve_exact(_finger(), _with_bad_rows((NAN, 0.05)).float()),
        _invalid_rows_flagged(1),
        id="exact-nan-f32",
    ),
    pytest.param(
        lambda _: solve_dls(_finger(), _with_bad_rows((NAN, 0.05), (INF, 0.0))),
        _invalid_rows_flagged(2),
        id="dls-nan-inf",
    ),
    pytest.param(
        lambda _: solve_exact(PlanarHand(), torch.cat((_reachable(4)[None], torch.full((1, 4, 2), NAN, dtype=F64)))),
        _hand_rows_flagged,
        id="exact-hand-nan",
    ),
    pytest.param(
        lambda _: _finger().is_reachable(_with_bad_rows((NAN, 0.0), (INF, 0.0))), _is_false, id="is-reachable-nan"
    ),
    # non-finite angles: FK propagates NaN row by row; a NaN initial guess of solve_dls gets the default guess
    pytest.param(_fk_rows(NAN), _nan_stays_in_its_row, id="fk-nan-theta"),
    pytest.param(_fk_rows(INF), _nan_stays_in_its_row, id="fk-inf-theta"),
    pytest.param(
        lambda _: solve_dls(_finger(), _reachable(2), initial=torch.full((2, 2), NAN, dtype=F64)),
        _all_solved,
        id="dls-nan-initial",
    ),
    pytest.param(_solved_from_nan_initial, _default_guess_used, id="dls-nan-initial-200"),
    # derivatives: first-order reverse mode only; forward mode and second order are refused, never zeros
    pytest.param(_derivative("jacfwd", "exact"), Raises(NotImplementedError, "forward-mode"), id="exact-jacfwd"),
    pytest.param(_derivative("jacfwd", "dls"), Raises(NotImplementedError, "forward-mode"), id="dls-jacfwd"),
    pytest.param(
        _derivative("jacrev2", "exact"), Raises(NotImplementedError, "second derivatives"), id="exact-jacrev-jacrev"
    ),
    pytest.param(
        _derivative("create_graph", "dls"), Raises(NotImplementedError, "second derivatives"), id="dls-create-graph"
    ),
    pytest.param(_derivative("hessian", "dls"), Raises(NotImplementedError, "second derivatives"), id="dls-hessian"),
    # joints at their limits: held, gradient 0 (one-sided on a resting limit), the free joints' block alone
    pytest.param(_gradient_at_bounds("locked"), _held_joints_get_zero, id="dls-gradient-locked-joint"),
    pytest.param(_gradient_at_bounds("resting"), _held_joints_get_zero, id="dls-gradient-joint-on-its-limit"),
    # targets in millimetres: UNREACHABLE, and the strict error says so
    pytest.param(
        lambda _: solve_exact(_finger(), torch.tensor([[30.0, 70.0]], dtype=F64), strict=True),
        Raises(ValueError, r"targets are in metres.*76\.1 m from the workspace: were the targets given in millimetres"),
        id="exact-millimetres",
    ),
    pytest.param(
        lambda _: solve_dls(_finger(), torch.tensor([[30.0, 70.0]], dtype=F64), strict=True),
        Raises(ValueError, r"UNREACHABLE 1: .*targets are in metres.*millimetres"),
        id="dls-millimetres",
    ),
    # whole-hand models
    pytest.param(
        lambda _: solve_dls(load_hand("coupled_hand"), _hand_targets(nan_tip=True)),
        _hand_nan_tip_flagged,
        id="hand-dls-nan-tip",
    ),
    pytest.param(
        lambda _: solve_dls(load_hand("coupled_hand"), _hand_targets(), weights=torch.tensor([1.0, -1.0, 1, 1, 1])),
        Raises(ValueError, r"weights must be finite and >= 0"),
        id="hand-dls-negative-weight",
    ),
    pytest.param(
        lambda _: solve_dls(load_hand("coupled_hand"), _hand_targets()[:, :4]),
        Raises(ValueError, r"targets must have shape \(\.\.\., 5, 3\) = one position per tip"),
        id="hand-dls-shape",
    ),
    pytest.param(
        _cli_solve(b"\x93NUMPY garbage", "garbage.npy"), _one_line_naming("garbage.npy"), id="cli-solve-garbage-npy"
    ),
    pytest.param(
        _cli_solve(b"0.05,0.05\n0.1\n", "ragged.csv"), _one_line_naming("ragged.csv: line 2"), id="cli-solve-ragged-csv"
    ),
    pytest.param(  # a finger of a hand file: the message names the command's option, not load_urdf's tip_link=
        _cli_solve(b"0.05,0.05\n", "planar.csv", model="hand"),
        _one_line_naming("choose one with --tips LINK"),
        id="cli-solve-planar-targets-hand-file-names-tips",
    ),
    # wrong trailing shapes, 0-d tensors, non-tensors
    pytest.param(
        lambda _: solve_exact(_finger(), torch.zeros(5, 3, dtype=F64)), Raises(ValueError, SHAPE), id="exact-shape"
    ),
    pytest.param(
        lambda _: solve_dls(_finger(), torch.zeros(2, 1, dtype=F64)), Raises(ValueError, SHAPE), id="dls-shape"
    ),
    pytest.param(lambda _: _finger()(torch.zeros(2, 3, dtype=F64)), Raises(ValueError, SHAPE), id="fk-shape"),
    pytest.param(
        lambda _: PlanarHand()(torch.zeros(3, 2, dtype=F64)),
        Raises(ValueError, r"shape \(\.\.\., 4, 2\)"),
        id="hand-shape",
    ),
    pytest.param(lambda _: PaperMLP()(torch.zeros(4, 3, dtype=F64)), Raises(ValueError, SHAPE), id="mlp-shape"),
    pytest.param(
        lambda _: AmortizedIK.load("index")(torch.zeros(4, 3, dtype=F64)),
        Raises(ValueError, SHAPE),
        id="amortized-shape",
    ),
    pytest.param(
        lambda _: solve_exact(_finger(), torch.tensor(0.05, dtype=F64)), Raises(ValueError, SHAPE), id="exact-0d"
    ),
    pytest.param(lambda _: _finger()(torch.tensor(0.5, dtype=F64)), Raises(ValueError, SHAPE), id="fk-0d"),
    pytest.param(
        lambda _: _finger().jacobian(torch.tensor(0.5, dtype=F64)), Raises(ValueError, SHAPE), id="jacobian-0d"
    ),
    pytest.param(lambda _: solve_exact(_finger(), [0.05, 0.05]), Raises(TypeError, "torch.Tensor"), id="exact-list"),
    # integer dtypes
    pytest.param(
        lambda _: solve_exact(_finger(), torch.zeros(3, 2, dtype=torch.int64)),
        Raises(TypeError, "floating-point.*int64"),
        id="exact-int64",
    ),
    pytest.param(
        lambda _: solve_dls(_finger(), torch.zeros(3, 2, dtype=torch.int32)),
        Raises(TypeError, "floating-point.*int32"),
        id="dls-int32",
    ),
    pytest.param(
        lambda _: _finger()(torch.zeros(3, 2, dtype=torch.int64)),
        Raises(TypeError, "floating-point.*int64"),
        id="fk-int64",
    ),
    # half precision: refused at every entry point (float32 or float64 expected)
    pytest.param(
        lambda _: solve_exact(_finger(), _reachable(3).half()),
        Raises(TypeError, r"targets must be float32 or float64, got torch\.float16"),
        id="exact-float16",
    ),
    pytest.param(
        lambda _: solve_dls(_finger(), _reachable(3).bfloat16()),
        Raises(TypeError, r"targets must be float32 or float64, got torch\.bfloat16"),
        id="dls-bfloat16",
    ),
    pytest.param(
        lambda _: _finger()(torch.zeros(3, 2, dtype=torch.float16)),
        Raises(TypeError, r"theta must be float32 or float64, got torch\.float16"),
        id="fk-float16",
    ),
    pytest.param(
        lambda _: AmortizedIK.load("index")(_reachable(3).half()),
        Raises(TypeError, r"targets must be float32 or float64, got torch\.float16"),
        id="amortized-float16",
    ),
    pytest.param(
        lambda _: CoupledFinger(INDEX, dtype=torch.float16),
        Raises(TypeError, r"dtype must be torch\.float32 or torch\.float64, got torch\.float16"),
        id="finger-storage-float16",
    ),
    pytest.param(
        lambda _: load_hand("coupled_hand", dtype=torch.bfloat16),
        Raises(TypeError, r"dtype must be torch\.float32 or torch\.float64, got torch\.bfloat16"),
        id="tree-storage-bfloat16",
    ),
    # mixed dtypes: the finger follows the input's dtype
    pytest.param(_mixed_dtype_fk, _fk_follows_input_dtype, id="fk-f64-finger-f32-theta"),
    pytest.param(
        lambda _: solve_exact(_finger(), _reachable(5, torch.float32)), _solved_in(torch.float32), id="exact-f32"
    ),
    pytest.param(
        lambda _: solve_exact(CoupledFinger(INDEX, dtype=torch.float32), _reachable(5)),
        _solved_in(F64),
        id="exact-f32-finger",
    ),
    pytest.param(lambda _: solve_dls(_finger(), _reachable(5, torch.float32)), _solved_in(torch.float32), id="dls-f32"),
    # mixed devices
    _cuda_row(
        lambda _: solve_exact(_finger(), _reachable(3).cuda()),
        Raises(ValueError, "on cuda.*finger is on cpu"),
        "exact-cuda-targets-cpu-finger",
    ),
    _cuda_row(
        lambda _: _finger().cuda()(torch.zeros(3, 2, dtype=F64)),
        Raises(ValueError, "on cpu.*finger is on cuda"),
        "fk-cpu-theta-cuda-finger",
    ),
    _cuda_row(
        lambda _: solve_dls(_finger(), _reachable(3).cuda()),
        Raises(ValueError, "on cuda.*finger is on cpu"),
        "dls-cuda-targets-cpu-finger",
    ),
    # empty batches
    pytest.param(lambda _: solve_exact(_finger(), torch.zeros(0, 2, dtype=F64)), _empty((0,)), id="exact-empty"),
    pytest.param(
        lambda _: solve_exact(PlanarHand(), torch.zeros(0, 4, 2, dtype=F64)), _empty((0, 4)), id="exact-hand-empty"
    ),
    pytest.param(lambda _: solve_dls(_finger(), torch.zeros(3, 0, 2, dtype=F64)), _empty((3, 0)), id="dls-empty"),
    pytest.param(lambda _: _finger()(torch.zeros(0, 2, dtype=F64)), _empty((0, 2)), id="fk-empty"),
    pytest.param(lambda _: _finger().jacobian(torch.zeros(0, 2, dtype=F64)), _empty((0, 2, 2)), id="jacobian-empty"),
    # batches too large to solve in one go: chunked
    pytest.param(_chunked, _same_results, id="exact-chunk-size-7"),
    # bad solver settings: a ValueError naming the setting and what it must be
    pytest.param(
        lambda _: solve_exact(_finger(), _reachable(3), tolerance=NAN),
        Raises(ValueError, r"solve_exact tolerance must be a finite number > 0 metres .*got nan"),
        id="exact-tolerance-nan",
    ),
    pytest.param(
        lambda _: solve_exact(_finger(), _reachable(3), tolerance=-1.0),
        Raises(ValueError, r"solve_exact tolerance must be a finite number > 0 metres .*got -1\.0"),
        id="exact-tolerance-negative",
    ),
    pytest.param(
        lambda _: solve_exact(_finger(), _reachable(3), chunk_size=0),
        Raises(ValueError, r"solve_exact chunk_size must be an int >= 1 .*got 0"),
        id="exact-chunk-size-0",
    ),
    pytest.param(
        lambda _: solve_exact(_finger(), _reachable(3), chunk_size=1.5),
        Raises(ValueError, r"solve_exact chunk_size must be an int >= 1 .*got 1\.5"),
        id="exact-chunk-size-1.5",
    ),
    pytest.param(
        lambda _: solve_dls(_finger(), _reachable(3), tolerance=NAN),
        Raises(ValueError, r"DLSSettings\.tolerance must be a finite number > 0 metres .*got nan"),
        id="dls-tolerance-nan",
    ),
    pytest.param(_big_batch, _all_solved, id="exact-3e6-float32", marks=pytest.mark.slow),
    # files
    pytest.param(
        lambda tmp_path: load_urdf(_write(tmp_path, "<robot name='x'><link name='a'>", "bad.urdf")),
        Raises(ValueError, r"bad\.urdf: malformed XML"),
        id="urdf-malformed",
    ),
    pytest.param(
        lambda tmp_path: load_urdf(_urdf_without_mimic(tmp_path)),
        Raises(ValueError, r"no_mimic\.urdf: the chain to 'index_tip' has no <mimic>"),
        id="urdf-no-mimic",
    ),
    pytest.param(
        lambda tmp_path: load_urdf(tmp_path / "missing.urdf"),
        Raises(ValueError, "cannot read the file"),
        id="urdf-missing",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_index_urdf(tmp_path, 'multiplier="0.6175"', 'multiplier="1e309"', "big.urdf")),
        Raises(ValueError, r"big\.urdf: joint 'index_dip' <mimic>: multiplier='1e309' overflows float64"),
        id="urdf-non-finite",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_index_urdf(tmp_path, 'xyz="0.05 0 0"', 'xyz="inf 0 0"', "inf.urdf")),
        Raises(ValueError, r"inf\.urdf: joint 'index_pip' <origin>: xyz='inf 0 0' is not 3 number\(s\)"),
        id="urdf-inf",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_index_urdf(tmp_path, '<axis xyz="0 0 1" />', '<axis xyz="0 0 1e-30" />', "a.urdf")),
        Raises(ValueError, r"a\.urdf: joint 'index_mcp' <axis>: xyz='0.0 0.0 1e-30' has norm 1e-30; expected a"),
        id="urdf-zero-axis",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_index_urdf(tmp_path, "<robot", '<!DOCTYPE r [<!ENTITY a "aa">]><robot', "e.urdf")),
        Raises(ValueError, r"e\.urdf: refused XML: a <!DOCTYPE> declaration: entity definitions are refused"),
        id="urdf-entities",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_index_urdf(tmp_path, "</robot>", "<a>" * 10**5 + "</a>" * 10**5 + "</robot>", "d")),
        Raises(ValueError, r"/d: refused XML: elements nested deeper than 64 levels"),
        id="urdf-deep-nesting",
    ),
    pytest.param(
        lambda tmp_path: load_urdf(_index_urdf(tmp_path, '"1.0"?>', '"1.0" encoding="UTF-16"?>', "u.urdf", "utf-16")),
        _loads_as_index,
        id="urdf-utf16",
    ),
    # what URDF does not define where it stands: ignored with one warning; hostile or meaningless input refused
    pytest.param(
        _warns_once(
            lambda tmp_path: load_hand(
                _index_urdf(
                    tmp_path,
                    '<link name="index_base" />',
                    '<link name="index_base"><origin xyz="0 0 1"/></link>',
                    "o.urdf",
                )
            )
        ),
        _index_loads_naming("link 'index_base': <origin>"),
        id="urdf-link-origin-ignored",
    ),
    pytest.param(
        _warns_once(lambda tmp_path: load_hand(_index_urdf(tmp_path, "</robot>", "<sensor/></robot>", "tag.urdf"))),
        _index_loads_naming("<robot>: <sensor>"),
        id="urdf-unknown-tag-ignored",
    ),
    pytest.param(
        _warns_once(
            lambda tmp_path: load_hand(_index_urdf(tmp_path, 'type="continuous"', 'type="continuous" x="1"', "a.urdf"))
        ),
        _index_loads_naming("joint 'index_mcp': attribute 'x'"),
        id="urdf-extra-attribute-ignored",
    ),
    pytest.param(
        lambda tmp_path: load_hand(
            _index_urdf(tmp_path, "</robot>", '<xacro:include filename="f.xacro"/></robot>', "x.urdf")
        ),
        Raises(ValueError, r"x\.urdf: an unprocessed xacro file \(<xacro:include>\); run xacro first"),
        id="urdf-xacro-include",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_index_urdf(tmp_path, "</robot>", '<xacro:finger prefix="l_"/></robot>', "x.urdf")),
        Raises(ValueError, r"x\.urdf: an unprocessed xacro file \(<xacro:finger>\); run xacro first"),
        id="urdf-xacro-macro-call",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_index_urdf(tmp_path, '"index_tip"', '"${prefix}index_tip"', "x.urdf")),
        Raises(ValueError, r"x\.urdf: an unprocessed xacro file \(<link name='\$\{prefix\}index_tip'>\); run xacro"),
        id="urdf-xacro-prefix",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_mimic_chain_urdf(tmp_path, "1e200", "1e200")),
        Raises(
            ValueError, r"chain\.urdf: the <mimic> of joint 'index_dip' follows 'index_pip' with multiplier 1e\+200"
        ),
        id="urdf-mimic-overflow-1e200",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_mimic_chain_urdf(tmp_path, "1e20", "1e20"), dtype=torch.float32),
        Raises(ValueError, r"'index_nail_joint' follows 'index_pip' with multiplier 1e\+40 .*float32's range"),
        id="urdf-mimic-chain-overflows-float32",
    ),
    pytest.param(
        lambda tmp_path: load_hand(_mimic_chain_urdf(tmp_path, "1e39", "1")),
        Raises(ValueError, r"'index_dip' follows 'index_pip' with multiplier 1e\+39 .*overflows"),
        id="urdf-mimic-overflow-1e39",
    ),
    pytest.param(
        lambda _: load_hand("hand16", tips=[]),
        Raises(ValueError, r"hand16\.urdf: tips is empty; name one or more links"),
        id="load-hand-tips-empty",
    ),
    pytest.param(
        lambda _: load_hand("hand16", tips=123),
        Raises(TypeError, r"tips must be a link name or a sequence of link names .* got 123"),
        id="load-hand-tips-int",
    ),
    pytest.param(
        lambda _: load_hand("coupled_hand").half(),
        Raises(TypeError, r"KinematicTree cannot be converted to torch\.float16: .*use \.float\(\) or \.double\(\)"),
        id="tree-half",
    ),
    pytest.param(
        lambda _: load_hand("coupled_hand").bfloat16(),
        Raises(TypeError, r"KinematicTree cannot be converted to torch\.bfloat16"),
        id="tree-bfloat16",
    ),
    pytest.param(
        lambda _: CoupledFinger(INDEX).half(),
        Raises(TypeError, r"CoupledFinger cannot be converted to torch\.float16"),
        id="finger-half",
    ),
    pytest.param(
        lambda _: PlanarHand().to(torch.bfloat16),
        Raises(TypeError, r"PlanarHand cannot be converted to torch\.bfloat16"),
        id="hand-bfloat16",
    ),
    pytest.param(
        lambda tmp_path: AmortizedIK.load(_write(tmp_path, b"\x00garbage\xff" * 100, "bad.pt")),
        Raises(ValueError, r"bad\.pt is not a readable AmortizedIK weights file"),
        id="weights-garbage",
    ),
    pytest.param(
        lambda tmp_path: AmortizedIK.load(
            _write(tmp_path, model_path("amortized_index.pt").read_bytes()[:500], "cut.pt")
        ),
        Raises(ValueError, r"cut\.pt is not a readable AmortizedIK weights file"),
        id="weights-truncated",
    ),
    pytest.param(
        lambda tmp_path: AmortizedIK.load(tmp_path / "missing.pt"),
        Raises(FileNotFoundError, "no AmortizedIK weights"),
        id="weights-missing",
    ),
    # optimizer state dicts
    pytest.param(
        lambda _: AdaptiveLR(PaperMLP().parameters()).load_state_dict({"state": {}}),
        Raises(KeyError, "param_groups"),
        id="adaptive-lr-no-param-groups",
    ),
    pytest.param(
        _load_garbled_state(lambda sd: sd["param_groups"][0].update(params=[0])),
        Raises(ValueError, "doesn't match the size"),
        id="adaptive-lr-wrong-group-size",
    ),
    pytest.param(
        lambda _: AdaptiveLR(PaperMLP().parameters()).load_state_dict({"state": {}, "param_groups": [{"params": [0]}]}),
        Raises(ValueError, r"a param group lacks \['P', 'Q', 'beta'"),
        id="adaptive-lr-group-without-settings",
    ),
    pytest.param(
        _load_garbled_state(lambda sd: sd["param_groups"][0].update(rule="nonsense")),
        Raises(ValueError, "Invalid rule"),
        id="adaptive-lr-bad-rule",
    ),
    pytest.param(
        _load_garbled_state(lambda sd: sd["state"][0].pop("eta")),
        Raises(ValueError, "eta"),
        id="adaptive-lr-missing-eta",
    ),
    pytest.param(
        _load_garbled_state(lambda sd: sd["state"][0].update(eta="garbage")),
        Raises(ValueError, "eta"),
        id="adaptive-lr-garbled-eta",
    ),
    pytest.param(
        _load_garbled_state(lambda sd: sd["param_groups"][0].update(beta=5.0)),
        Raises(ValueError, "Invalid beta"),
        id="adaptive-lr-bad-beta",
    ),
    pytest.param(
        _load_garbled_state(lambda sd: sd["state"][0].update(eta=torch.zeros(3, dtype=F64))),
        Raises(
            ValueError, r"'eta' of parameter 0 must be of the group's network shape \(\), got torch.float64 of shape"
        ),
        id="adaptive-lr-eta-wrong-shape",
    ),
    pytest.param(
        _load_garbled_state(lambda sd: sd["state"][0].update(run_up=torch.tensor(0.5))),
        Raises(ValueError, "'run_up' of parameter 0 must be a tensor of integer counts >= 0"),
        id="adaptive-lr-fractional-counter",
    ),
    pytest.param(_refused_group_not_added, _one_group, id="adaptive-lr-refused-group-not-added"),
    pytest.param(_step_refused_by_a_later_group, _nothing_moved, id="adaptive-lr-no-partial-step"),
    # seeds past 2**63, rates that could stick
    pytest.param(_cli_exit("reproduce", "--seed", str(2**64)), _one_line_usage_error, id="reproduce-seed-2-64"),
    pytest.param(
        _cli_exit("study", "--seed", str(2**64 - 5), "--seeds", "20"), _one_line_usage_error, id="study-seeds-past-2-64"
    ),
    pytest.param(_stepped_two_networks(2**63 - 1), _rates_set_and_finite, id="adaptive-lr-seed-2-63-minus-1"),
    pytest.param(
        lambda _: AdaptiveLR(PaperMLP().parameters(), seed=2**64),
        Raises(ValueError, r"Invalid seed value: 18446744073709551616, expected .* in \[0, 2\*\*64\)"),
        id="adaptive-lr-seed-2-64",
    ),
    pytest.param(_zero_then_nonzero_errors, _eta0_from_first_nonzero, id="adaptive-lr-zero-first-errors"),
    pytest.param(_one_non_finite_step(NAN), _rates_set_and_finite, id="adaptive-lr-nan-errors"),
    pytest.param(_one_non_finite_step(INF), _rates_set_and_finite, id="adaptive-lr-inf-errors"),
    # the online learner: its seeds and the fingers it trains on
    pytest.param(
        _online(_finger, seed=1.5),
        Raises(ValueError, r"seed must be an int in \[0, 2\*\*64\) .* got 1\.5"),
        id="online-seed-float",
    ),
    pytest.param(
        lambda _: solve_exact(load_hand("hand16"), torch.zeros(1, 5, 3, dtype=F64)),
        Raises(TypeError, r"solve_exact needs .*PlanarClosedForm.* got KinematicTree, .*solve_dls"),
        id="exact-kinematic-tree",
    ),
    pytest.param(
        _online(lambda: load_hand("coupled_hand")),
        Raises(TypeError, r"a CoupledFinger or a PlanarHand .* got KinematicTree"),
        id="online-kinematic-tree",
    ),
    # retargeting: the operator frame and dex-retargeting configs
    pytest.param(
        lambda _: to_operator_frame(torch.zeros(4, 21, 2)),
        Raises(ValueError, r"landmarks must have shape \(\.\.\., 21, 3\) .* got \(4, 21, 2\)"),
        id="operator-frame-shape",
    ),
    pytest.param(
        lambda tmp_path: Retargeter.from_dex_config(
            _write(tmp_path, _RETARGET_CONFIG + "  scaling_facter: 1\n", "c.yml")
        ),
        Raises(ValueError, r"c\.yml: unknown keys \['scaling_facter'\]; dex-retargeting's keys are"),
        id="retarget-config-unknown-key",
    ),
    pytest.param(
        lambda tmp_path: Retargeter.from_dex_config(
            _write(tmp_path, _RETARGET_CONFIG.replace("ring_tip", "ring_tipp"), "c.yml")
        ),
        Raises(ValueError, r"links \['ring_tipp'\] are not links of hand16\.urdf; its links are"),
        id="retarget-config-missing-link",
    ),
    pytest.param(
        lambda tmp_path: Retargeter.from_dex_config(
            _write(tmp_path, _RETARGET_CONFIG.replace("hand16.urdf", "absent.urdf"), "c.yml")
        ),
        Raises(ValueError, r"urdf_path 'absent\.urdf' is not a file \(looked for .*\); pass urdf_dir="),
        id="retarget-config-missing-urdf",
    ),
    pytest.param(
        lambda _: Retargeter.from_dex_config("hand16_vector", regularisation=0.0),
        Raises(TypeError, r"unknown override 'regularisation'; the overrides are"),
        id="retarget-config-unknown-override",
    ),
    pytest.param(lambda _: _fk_inside_limits(), _all_solved, id="exact-fk-inside-limits"),
]


@pytest.mark.parametrize(("run", "expected"), ROWS)
def test_bad_input(run, expected, tmp_path):
    if isinstance(expected, Raises):
        with pytest.raises(expected.error, match=expected.match):
            run(tmp_path)
    else:
        expected(run(tmp_path))


def _fk_inside_limits():
    """``solve_exact`` of the finger's own fingertips, joints inside limits that ask for theta1 past pi,
    theta1 below -pi, a negative theta2, and theta2 near pi where abs(g) falls below the branch's r_min."""
    from fingerik_torch import FingerSpec

    specs = [
        FingerSpec("past", INDEX.lengths, INDEX.coupling, limits=((2.5, 4.0), (0.0, 2.0))),
        FingerSpec("below", INDEX.lengths, INDEX.coupling, limits=((-5.0, -3.0), (0.0, 2.0))),
        FingerSpec("negative", INDEX.lengths, INDEX.coupling, limits=((-1.0, 1.0), (-2.0, -0.1))),
        FingerSpec("folded", (0.04, 0.03, 0.02), 2.0, limits=((-math.pi, math.pi), (-math.pi, math.pi))),
    ]
    hand = PlanarHand(specs)
    theta = torch.tensor([[[3.5, 0.8], [-4.0, 1.0], [0.3, -1.0], [0.4, 3.0]]], dtype=F64)
    return solve_exact(hand, hand(theta.expand(3, -1, -1)))


# whole-hand solve_dls: shapes, weights, huge targets, models without joints ------------------------------
def _coupled_targets(last: int = 3) -> torch.Tensor:
    model = load_hand("coupled_hand")
    return model(model.limits.mean(-1).expand(2, -1))[..., :last] if last <= 3 else torch.zeros(2, 5, last)


def _huge_unreachable(result) -> None:
    assert result.status.tolist() == [Status.UNREACHABLE] * 2 and bool(result.error.isfinite().all())


SOLVER_ROWS = [
    pytest.param(
        lambda _, last=last: solve_dls(load_hand("coupled_hand"), _coupled_targets(last)),
        Raises(ValueError, r"targets must have shape \(\.\.\., 5, 3\).* got \(2, 5, " + f"{last}"),
        id=f"hand-dls-last-dimension-{last}",
    )
    for last in (1, 2, 4)
] + [
    pytest.param(
        lambda _: solve_dls(load_hand("coupled_hand"), _coupled_targets(), weights="abc"),
        Raises(TypeError, r"weights must be a tensor or a sequence of numbers of shape \(5,\)"),
        id="hand-dls-weights-string",
    ),
    pytest.param(
        lambda _: solve_dls(load_hand("coupled_hand"), torch.full((2, 5, 3), 1e150, dtype=F64)),
        _huge_unreachable,
        id="hand-dls-targets-1e150",
    ),
    pytest.param(
        lambda _: solve_dls(load_hand("coupled_hand"), _coupled_targets(), restarts=1.5),
        Raises(ValueError, r"restarts must be an int >= 1, got 1.5"),
        id="hand-dls-restarts-float",
    ),
]


@pytest.mark.parametrize(("run", "expected"), SOLVER_ROWS)
def test_bad_solver_input(run, expected, tmp_path):
    if isinstance(expected, Raises):
        with pytest.raises(expected.error, match=expected.match):
            run(tmp_path)
    else:
        expected(run(tmp_path))
