"""Side by side with dex-retargeting (optional, the ``bench`` extra): the same configs, URDFs and frames."""

import numpy as np
import pytest
import torch

pytest.importorskip(
    "dex_retargeting.retargeting_config", reason="dex_retargeting (the optional bench extra) is not installed"
)

from fingerik_torch.benchmark.retarget import DexRetargeting, dex_from_theta, theta_from_dex
from fingerik_torch.retarget import Retargeter
from fingerik_torch.retarget.config import config_names
from fingerik_torch.retarget.human import human_motion

HAND = "hand16_vector"


def test_every_bundled_config_builds_in_dex_retargeting():
    """Our configs are in dex-retargeting's format: it reads and builds every one, on the same joints."""
    for name in config_names():
        dex = DexRetargeting(name)
        ours = Retargeter.from_dex_config(name)
        assert set(ours.joint_names) == set(dex.optimizer.target_joint_names), name
        assert set(dex.joint_names) == set(ours.full_joint_names), name


@pytest.mark.parametrize("name", ["inspire_like_vector", "shadow_like_position"])
def test_same_links_as_pinocchio(name):
    """Our FK of the config's links equals dex-retargeting's Pinocchio model at the same joints (mimics and a
    free base included)."""
    rt = Retargeter.from_dex_config(name)
    dex = DexRetargeting(name)
    lower, upper = rt.limits.clamp(-1.0, 1.0).unbind(-1)
    theta = lower + torch.rand(5, rt.dof, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * (
        upper - lower
    )
    ours = rt.model(theta)  # (5, L, 3) over rt.objective.links
    robot = dex.optimizer.robot
    for pose, qpos in zip(ours, dex_from_theta(rt, dex, theta), strict=True):
        robot.compute_forward_kinematics(qpos)
        theirs = np.stack([robot.get_link_pose(robot.get_link_index(link))[:3, 3] for link in rt.objective.links])
        np.testing.assert_allclose(pose.numpy(), theirs, atol=1e-9)
    torch.testing.assert_close(theta_from_dex(rt, dex, dex_from_theta(rt, dex, theta)), theta)


@pytest.mark.slow
def test_vector_cost_at_most_dex_retargeting_s():
    """With the temporal term off in both, each frame's cost (dex-retargeting's own objective evaluating both
    answers) is at most dex-retargeting's on at least 90% of the frames, and lower on average."""
    keypoints = human_motion("mixed", 30, noise=0.001, seed=11).keypoints
    rt = Retargeter.from_dex_config(HAND, regularization=0.0, low_pass_alpha=1.0)
    dex = DexRetargeting(HAND, normal_delta=0.0, low_pass_alpha=1.0)
    with torch.no_grad():
        ours = dex_from_theta(rt, dex, rt.retarget(keypoints).theta)
    theirs = dex.run(keypoints.numpy())
    frames = keypoints.numpy()
    our_cost = np.array([dex.cost(frame, q) for frame, q in zip(frames, ours, strict=True)])
    their_cost = np.array([dex.cost(frame, q) for frame, q in zip(frames, theirs, strict=True)])
    assert np.mean(our_cost <= their_cost * (1 + 1e-6) + 1e-12) >= 0.9
    assert our_cost.mean() < their_cost.mean()


@pytest.mark.slow
def test_the_benchmark_suite_runs_side_by_side():
    from fingerik_torch.benchmark import retarget
    from fingerik_torch.benchmark.run import parse_args

    arguments = ["--suites", "retarget", "--retarget-configs", "inspire_like_dexpilot", "--retarget-frames", "8"]
    suite = retarget.run(parse_args([*arguments, "--retarget-sequences", "1", "--quiet"]), ["cpu"])
    methods = {row["method"] for row in suite.rows if "method" in row}
    assert {"dex-retargeting online", "ours online (step)"} <= methods and not suite.skipped
    measures = {row["measure"] for row in suite.rows if "measure" in row}
    assert any(measure.startswith("DexPilot thumb-finger gap") for measure in measures)
    assert all(item["verdict"] in ("PASS", "FAIL") for item in suite.bars)
    assert "| inspire_like_dexpilot | dex-retargeting online |" in suite.table


@pytest.mark.slow
def test_offline_vector_cost_at_most_dex_retargeting_s():
    """The same bar for offline retargeting (every frame at once) against dex-retargeting's
    causal answer clamped into the URDF's limits (dex-retargeting widens every limit by 1e-3 rad, a looser
    problem), and a mean cost lower than its raw answer's."""
    keypoints = human_motion("mixed", 60, noise=0.001, seed=12).keypoints
    rt = Retargeter.from_dex_config(HAND, regularization=0.0, low_pass_alpha=1.0)
    dex = DexRetargeting(HAND, normal_delta=0.0, low_pass_alpha=1.0)
    with torch.no_grad():
        ours = dex_from_theta(rt, dex, rt.retarget(keypoints, causal=False).theta)
    theirs = dex.run(keypoints.numpy())
    lower, upper = rt.limits.T
    clamped = dex_from_theta(rt, dex, theta_from_dex(rt, dex, theirs).clamp(lower, upper))
    frames = keypoints.numpy()
    our_cost = np.array([dex.cost(frame, q) for frame, q in zip(frames, ours, strict=True)])
    their_cost = np.array([dex.cost(frame, q) for frame, q in zip(frames, theirs, strict=True)])
    clamped_cost = np.array([dex.cost(frame, q) for frame, q in zip(frames, clamped, strict=True)])
    assert np.mean(our_cost <= clamped_cost * (1 + 1e-6) + 1e-12) >= 0.9
    assert our_cost.mean() < their_cost.mean()
