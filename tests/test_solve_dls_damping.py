"""The initial damping of a whole-hand model per unit: from the default start a redundant finger (more joints than
its tip's coordinates) or one with an unbounded joint starts at mu = 1, another at 1e-3; an explicit ``damping`` and a
warm start set every unit's; the core takes one value per unit (``LeastSquaresSettings.unit_damping``) and iterates
each unit as if it were solved alone with its own."""

import pytest
import torch

from fingerik_torch import PlanarHand, Status, load_hand, solve_dls
from fingerik_torch.benchmark.common import joints_within_limits
from fingerik_torch.solve.dls_settings import DLSSettings
from fingerik_torch.solve.least_squares import LeastSquaresSettings, LinkResidual, solve_least_squares
from fingerik_torch.solve.lm import core_settings, determined_units
from fingerik_torch.solve.structure import structure_of


def _joint(name, parent, child, axis, xyz, lower=-0.5, upper=1.5):
    return (
        f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}"/><axis xyz="{axis}"/><limit lower="{lower}" upper="{upper}" effort="1" velocity="1"/>'
        "</joint>"
    )


# a hand of two fingers that share no joint: a 4-joint spatial finger (redundant for its one 3-D tip) and a 2-joint
# one (not: 2 joints for 3 coordinates)
MIXED = (
    '<robot name="mixed"><link name="palm"/>'
    + "".join(f'<link name="{name}"/>' for name in ("a1", "a2", "a3", "a4", "a_tip", "b1", "b2", "b_tip"))
    + _joint("a_yaw", "palm", "a1", "0 0 1", "0.02 0 0.05")
    + _joint("a_pitch", "a1", "a2", "0 1 0", "0 0 0")
    + _joint("a_mid", "a2", "a3", "0 1 0", "0 0 0.04")
    + _joint("a_end", "a3", "a4", "0 1 0", "0 0 0.03")
    + '<joint name="a_fix" type="fixed"><parent link="a4"/><child link="a_tip"/><origin xyz="0 0 0.02"/></joint>'
    + _joint("b_yaw", "palm", "b1", "1 0 0", "-0.02 0 0.04")
    + _joint("b_pitch", "b1", "b2", "0 1 0", "0 0 0.03")
    + '<joint name="b_fix" type="fixed"><parent link="b2"/><child link="b_tip"/><origin xyz="0 0 0.03"/></joint>'
    + "</robot>"
)


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    path = tmp_path_factory.mktemp("mixed") / "mixed.urdf"
    path.write_text(MIXED)
    return load_hand(path).double()


def test_a_redundant_and_a_determined_unit_get_their_own_initial_damping(mixed):
    structure = structure_of(mixed)
    assert structure.redundant == (True, False)
    determined = determined_units(mixed, structure)
    assert determined == (False, True)
    cold = core_settings(DLSSettings(), torch.float64, 64, determined=determined)
    assert cold.unit_damping == (1.0, 1e-3)
    warm = core_settings(DLSSettings(), torch.float64, 64, warm=True, determined=determined)
    assert (warm.damping, warm.unit_damping) == (1e-3, None)
    given = core_settings(DLSSettings(damping=0.05), torch.float64, 64, determined=determined)
    assert (given.damping, given.unit_damping) == (0.05, None)


@pytest.mark.parametrize("name", ["coupled_hand", "inspire_like", "svh_like", "hand16", "shadow_like", "paper"])
def test_the_bundled_hands_units_start_at_one_damping_each(name):
    model = PlanarHand().to_tree() if name == "paper" else load_hand(name)
    structure = structure_of(model)
    determined = determined_units(model, structure)
    settings = core_settings(DLSSettings(), torch.float64, 64, determined=determined)
    joints = torch.bincount(structure.joint_unit)
    tips = torch.bincount(structure.moved_tip_unit, minlength=joints.numel())
    redundant = joints > 3 * tips
    assert structure.redundant == tuple(redundant.tolist())
    bounded = bool(model.limits.isfinite().all())  # the paper's fingers' joints have no limits: they start at 0
    assert determined == tuple((~redundant & bounded).tolist())
    assert settings.unit_damping is None
    assert settings.damping == (1e-3 if bounded and not bool(redundant.any()) else 1.0)


@pytest.mark.parametrize("count", [3, 40])  # the float path and the batched one
def test_the_core_iterates_each_unit_with_its_own_initial_damping(mixed, count):
    """Independent units: each unit's joints and iterations under ``unit_damping`` are those of a solve with its
    value for every unit."""
    targets = mixed(joints_within_limits(mixed, count, 3, 0.05))
    lower, upper = mixed.limits.unbind(-1)
    start = torch.full((count, mixed.dof), 0.5, dtype=torch.float64)
    term = LinkResidual(torch.arange(2), None, targets, torch.ones(count, 2), tolerance=1e-12)
    units = structure_of(mixed).joint_unit

    def solve(**damping):
        settings = LeastSquaresSettings(second_order=False, **damping)
        return solve_least_squares(mixed, [term], start, lower, upper, settings=settings, units=units)

    both, first, second = solve(unit_damping=(1.0, 1e-3)), solve(damping=1.0), solve(damping=1e-3)
    for unit, alone in ((0, first), (1, second)):
        joints = units == unit
        assert torch.equal(both.theta[:, joints], alone.theta[:, joints])
        assert torch.equal(both.unit_iterations[:, unit], alone.unit_iterations[:, unit])
    assert not torch.equal(first.unit_iterations, second.unit_iterations)  # the damping made a difference


def test_unit_damping_is_checked(mixed):
    with pytest.raises(ValueError, match="damping_min"):
        LeastSquaresSettings(unit_damping=(1.0, 0.0))
    lower, upper = mixed.limits.unbind(-1)
    units = structure_of(mixed).joint_unit
    settings = LeastSquaresSettings(unit_damping=(1.0, 1e-3, 1e-3))
    for count in (2, 40):  # the float path and the batched one name the mismatch
        targets = mixed(joints_within_limits(mixed, count, 0, 0.05))
        term = LinkResidual(torch.arange(2), None, targets, torch.ones(count, 2), tolerance=1e-12)
        start = torch.zeros(count, mixed.dof, dtype=torch.float64)
        with pytest.raises(ValueError, match="3 values for 2 units"):
            solve_least_squares(mixed, [term], start, lower, upper, settings=settings, units=units)


def test_an_explicit_damping_applies_to_every_unit(mixed):
    targets = mixed(joints_within_limits(mixed, 5, 1, 0.05))
    default, given = solve_dls(mixed, targets, restarts=1), solve_dls(mixed, targets, restarts=1, damping=1e-3)
    assert (default.status == Status.SOLVED).all() and (given.status == Status.SOLVED).all()
    # the redundant finger from 1e-3 takes other steps than from its default 1: its joints differ
    assert not torch.equal(default.theta[:, :4], given.theta[:, :4])
    assert torch.equal(default.theta[:, 4:], given.theta[:, 4:])  # the other finger starts at 1e-3 either way
    assert torch.equal(solve_dls(mixed, targets, restarts=1, damping=1.0).theta[:, :4], default.theta[:, :4])


def test_the_few_target_path_and_the_batched_one_agree_on_each_units_damping(mixed, monkeypatch):
    monkeypatch.setattr("fingerik_torch.solve.least_squares.FLOAT_TAIL_SAMPLES", 0)  # batched to the end
    targets = mixed(joints_within_limits(mixed, 40, 5, 0.05))
    targets[3, 1] += 0.2  # the second finger's tip out of reach
    few, batched = solve_dls(mixed, targets[:4], restarts=1), solve_dls(mixed, targets, restarts=1)
    assert few.status.tolist() == batched.status[:4].tolist() == [Status.SOLVED] * 3 + [Status.UNREACHABLE]
    torch.testing.assert_close(few.theta, batched.theta[:4], rtol=0, atol=1e-9)
    assert torch.equal(few.iterations, batched.iterations[:4])
