"""``fingerik retarget CONFIG KEYPOINTS.npy --out DIR``: a recording of human keypoints to robot joints.

The keypoints ``(F, 21, 3)`` (or ``(F, 63)``) in metres come from a ``.npy`` read through a memory map,
in the operator frame (or, with ``--landmarks``, MediaPipe world landmarks that ``to_operator_frame``
turns into it). Online (default) every frame is one ``Retargeter.step``, the state (previous solution,
DexPilot's hysteresis, the low-pass filter) carried across the whole recording; ``--offline`` solves
chunks of frames at once (``retarget(causal=False)``), each starting from the last joints of the one
before. A progress bar runs on stderr. Outputs in ``--out`` (all of them, or none if the run fails):

* ``joints.npy`` ``(F, D)`` and ``joints.csv`` (a header of ``joint_names``): the independent joints;
* ``full_joints.npy`` ``(F, n)`` and ``full_joints.csv``: every moving joint (mimics included);
* ``valid.npy`` ``(F,)`` bool: False where the frame had a non-finite keypoint (the joints held);
* ``trajectories.png``: every joint against the frame; ``frames.png``: the human keypoints above the
  robot hand at a few frames; ``summary.json``: the config, counts and the run's frames per second.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .arguments import number

if TYPE_CHECKING:
    from ..retarget.retargeter import Retargeter

__all__ = ["RetargetInputError", "add_parser", "read_keypoints", "run_retarget"]

CHUNK = 256
"""Frames per chunk of the offline mode and of the output writes."""
PREVIEW_FRAMES = 4
"""Frames drawn in ``frames.png``."""
MEDIAPIPE_PARENTS = (None, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)
"""The parent keypoint of each of the 21 (the skeleton drawn for the human hand)."""
_FRACTION = number(lambda value: 0.0 < value <= 1.0, "a number in (0, 1] (1: no filter)")
_WEIGHT = number(lambda value: math.isfinite(value) and value >= 0.0, "a finite number >= 0 (0: no temporal term)")


class RetargetInputError(ValueError):
    """A bad keypoints file, config or option; the message is one line."""


def read_keypoints(path: Path) -> np.ndarray:
    """The keypoints of ``path`` as a read-only ``(F, 21, 3)`` memory map (or array).

    Raises:
        RetargetInputError: not a readable ``.npy`` of real numbers with 21 x 3 per frame.
    """
    if path.suffix.lower() != ".npy":
        raise RetargetInputError(f"{path}: keypoints must be a .npy file, got {path.suffix or 'no suffix'!r}")
    if not path.is_file():
        raise RetargetInputError(f"{path}: no such file")
    try:
        array = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:
        raise RetargetInputError(f"{path}: not a readable .npy array ({error})") from None
    if not isinstance(array, np.ndarray) or array.dtype.kind not in "fiu":
        raise RetargetInputError(f"{path}: expected an array of real numbers, got {getattr(array, 'dtype', array)}")
    if array.ndim == 2 and array.shape[1] == 63:
        array = array.reshape(array.shape[0], 21, 3)
    if array.ndim != 3 or array.shape[1:] != (21, 3):
        raise RetargetInputError(
            f"{path}: expected keypoints of shape (F, 21, 3) or (F, 63): 21 MediaPipe hand keypoints per frame, "
            f"got {array.shape}"
        )
    if array.shape[0] == 0:
        raise RetargetInputError(f"{path}: the recording has no frames")
    return array


def _skeleton(keypoints: Any) -> Any:
    """The 21 keypoints as a model ``draw_hand`` draws: a link per keypoint joined to its parent keypoint."""
    import torch

    from ..retarget.frame import NUM_KEYPOINTS
    from ..retarget.human import KEYPOINT_NAMES

    class Keypoints:
        name = "human keypoints"
        link_names = KEYPOINT_NAMES
        link_parents = tuple(None if parent is None else KEYPOINT_NAMES[parent] for parent in MEDIAPIPE_PARENTS)
        tip_names = tuple(KEYPOINT_NAMES[k] for k in (4, 8, 12, 16, 20))
        dof = 3 * NUM_KEYPOINTS
        limits = torch.zeros(dof, 2, dtype=torch.float64)
        device = limits.device

        def frames(self, q: torch.Tensor) -> torch.Tensor:
            poses = torch.eye(4, dtype=q.dtype).expand(*q.shape[:-1], NUM_KEYPOINTS, 4, 4).clone()
            poses[..., :3, 3] = q.reshape(*q.shape[:-1], NUM_KEYPOINTS, 3)
            return poses

    return Keypoints(), torch.as_tensor(keypoints).reshape(len(keypoints), -1)


def _render(figure: Any) -> np.ndarray:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())


def frames_figure(
    path: Path, retargeter: Retargeter, human: np.ndarray, theta: np.ndarray, frames: Sequence[int]
) -> None:
    """``path``: the human keypoints ``human`` ``(K, 21, 3)`` (top) above the robot hand at ``theta`` ``(K, D)``
    (bottom), K panels titled with the ``frames`` they are, drawn by ``draw_hand``."""
    import torch
    from matplotlib import image

    from ..draw import draw_hand
    from ..output import write_atomic

    titles = [f"frame {frame}" for frame in frames]
    skeleton, poses = _skeleton(human)
    top = _render(draw_hand(skeleton, poses, titles=[f"human, {title}" for title in titles]))
    robot = torch.as_tensor(theta, dtype=retargeter.limits.dtype)
    bottom = _render(draw_hand(retargeter.model, robot, titles=[f"{retargeter.model.name}, {t}" for t in titles]))
    width = max(top.shape[1], bottom.shape[1])
    rows = [np.pad(part, ((0, 0), (0, width - part.shape[1]), (0, 0)), constant_values=255) for part in (top, bottom)]
    write_atomic(path, lambda file: image.imsave(file, np.concatenate(rows), format="png"))


def trajectories_figure(path: Path, names: Sequence[str], theta: np.ndarray, valid: np.ndarray) -> None:
    """``path``: every joint of ``theta`` ``(F, D)`` against the frame, the frames not ``valid`` shaded."""
    from matplotlib.figure import Figure

    from ..output import save_figure

    figure = Figure(figsize=(10.0, 5.0), layout="constrained")
    axes = figure.add_subplot()
    frames = np.arange(len(theta))
    for column, name in enumerate(names):
        axes.plot(frames, theta[:, column], linewidth=1.0, label=name)
    for frame in np.flatnonzero(~valid):
        axes.axvspan(frame - 0.5, frame + 0.5, color="0.85", linewidth=0)
    axes.set_xlabel("frame")
    axes.set_ylabel("joint (rad, or m for a prismatic joint)")
    axes.set_title(
        f"{len(names)} joints over {len(theta)} frames" + (" (grey: dropped frames)" if (~valid).any() else "")
    )
    axes.legend(fontsize=6, ncol=max(1, math.ceil(len(names) / 12)), loc="upper left", bbox_to_anchor=(1.0, 1.0))
    save_figure(figure, path)


def run_retarget(args: argparse.Namespace) -> dict[str, Any]:
    """Retarget the recording ``args.keypoints`` with ``args.config`` into ``args.out`` (module docstring);
    returns the summary written to ``summary.json``.

    Raises:
        RetargetInputError: a bad keypoints file, config or override, with a one-line message.
    """
    import torch

    from ..output import Progress, output_files, prepare_output_dir
    from ..retarget.config import config_file
    from ..retarget.frame import to_operator_frame
    from ..retarget.retargeter import Retargeter

    keypoints = read_keypoints(args.keypoints)
    overrides = {"regularization": args.regularization, "low_pass_alpha": args.low_pass_alpha}
    overrides = {key: value for key, value in overrides.items() if value is not None}
    try:
        config = config_file(args.config)
        retargeter = Retargeter.from_dex_config(config, args.urdf_dir, **overrides)
    except (ValueError, TypeError, OSError) as error:
        raise RetargetInputError(f"{args.config}: {error}".replace("\n", " ")) from None
    out = prepare_output_dir(args.out)
    count, dof, full = len(keypoints), retargeter.dof, len(retargeter.full_joint_names)
    paths = {name: out / name for name in ("joints.npy", "joints.csv", "full_joints.npy", "full_joints.csv")}
    paths |= {name: out / name for name in ("valid.npy", "trajectories.png", "frames.png", "summary.json")}
    start = time.perf_counter()
    with output_files(inputs=[args.keypoints, config, retargeter.config.urdf_path]) as files:
        theta = np.lib.format.open_memmap(files.stage(paths["joints.npy"]), "w+", np.float64, (count, dof))
        joints = np.lib.format.open_memmap(files.stage(paths["full_joints.npy"]), "w+", np.float64, (count, full))
        valid = np.zeros(count, dtype=bool)
        with (
            files.stage(paths["joints.csv"]).open("w", encoding="utf-8") as theta_csv,
            files.stage(paths["full_joints.csv"]).open("w", encoding="utf-8") as joints_csv,
            Progress(count, f"retarget {Path(str(args.config)).stem}", enabled=not args.quiet) as bar,
        ):
            theta_csv.write(",".join(retargeter.joint_names) + "\n")
            joints_csv.write(",".join(retargeter.full_joint_names) + "\n")
            previous = None
            for begin in range(0, count, CHUNK):
                end = min(begin + CHUNK, count)
                chunk = torch.from_numpy(np.array(keypoints[begin:end], dtype=np.float64))
                if args.landmarks:
                    chunk = torch.as_tensor(to_operator_frame(chunk, args.hand))  # a tensor in, a tensor out
                ok = chunk.isfinite().all(-1).all(-1)
                try:
                    with torch.no_grad():
                        if args.offline:
                            solved = retargeter.retarget(chunk, causal=False, initial=previous).theta
                        else:
                            solved = torch.stack([retargeter.step(frame) for frame in chunk])
                except ValueError as error:  # keypoints the retargeter refuses (millimetres)
                    raise RetargetInputError(f"{args.keypoints}: frames {begin}-{end - 1}: {error}") from None
                previous = solved[-1]
                full_chunk = retargeter.model.joints(solved)
                theta[begin:end], joints[begin:end], valid[begin:end] = solved.numpy(), full_chunk.numpy(), ok.numpy()
                np.savetxt(theta_csv, theta[begin:end], delimiter=",", fmt="%.9g")
                np.savetxt(joints_csv, joints[begin:end], delimiter=",", fmt="%.9g")
                bar.advance(end - begin, note=f"{int((~valid[:end]).sum())} dropped")
        seconds = time.perf_counter() - start
        theta.flush()
        joints.flush()
        files.write(paths["valid.npy"], lambda file: np.save(file, valid))
        trajectories_figure(paths["trajectories.png"], retargeter.joint_names, np.asarray(theta), valid)
        shown = np.flatnonzero(valid)
        picks = shown[np.linspace(0, len(shown) - 1, min(PREVIEW_FRAMES, len(shown))).round().astype(int)]
        if len(picks):
            human = np.asarray(keypoints, dtype=np.float64)[picks]
            if args.landmarks:
                human = to_operator_frame(human, args.hand)
            frames_figure(paths["frames.png"], retargeter, human, np.asarray(theta)[picks], picks.tolist())
        summary = {
            "config": str(config),
            "urdf": str(retargeter.config.urdf_path),
            "type": retargeter.config.type,
            "mode": "offline" if args.offline else "online",
            "frames": count,
            "dropped_frames": int((~valid).sum()),
            "joint_names": list(retargeter.joint_names),
            "frames_per_second": count / seconds if seconds > 0 else None,
            "files": sorted(str(path) for path in paths.values() if path.name != "frames.png" or len(picks)),
        }
        files.write(paths["summary.json"], lambda file: file.write((json.dumps(summary, indent=2) + "\n").encode()))
    return summary


def retarget(args: argparse.Namespace) -> int:
    """The ``fingerik retarget`` subcommand."""
    from .arguments import CommandError

    try:
        summary = run_retarget(args)
    except RetargetInputError as error:
        raise CommandError(str(error)) from None
    rate = summary["frames_per_second"]
    print(
        f"{summary['frames']:,} frames ({summary['dropped_frames']:,} dropped), {summary['mode']}, "
        f"{'-' if rate is None else f'{rate:,.0f}'} frames/s"
    )
    for path in summary["files"]:
        print(path)
    return 0


def add_parser(commands: argparse._SubParsersAction) -> None:
    """Add ``fingerik retarget`` to the subcommands."""
    parser = commands.add_parser(
        "retarget",
        help="retarget a .npy recording of human hand keypoints to a robot hand (a dex-retargeting config)",
        description="Retarget the human hand keypoints of a .npy recording (F x 21 x 3, metres, operator frame) "
        "to a robot hand with a dex-retargeting YAML config, frame by frame (or --offline), and write the joints "
        "(.npy and .csv), their plot and a figure of the robot beside the human at a few frames to --out, all of "
        "them or, if the run fails, none.",
    )
    parser.add_argument("config", help="a dex-retargeting config (.yml) or a bundled one, e.g. leap_like_vector")
    parser.add_argument("keypoints", type=Path, help="F x 21 x 3 (or F x 63) keypoints in metres (.npy)")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created if missing)")
    parser.add_argument("--urdf-dir", type=Path, default=None, metavar="DIR", help="the folder of the config's URDF")
    parser.add_argument("--offline", action="store_true", help="solve chunks of frames at once (not causal)")
    parser.add_argument(
        "--landmarks", action="store_true", help="the keypoints are MediaPipe world landmarks: to the operator frame"
    )
    parser.add_argument("--hand", choices=("right", "left"), default="right", help="the hand of --landmarks")
    parser.add_argument("--regularization", type=_WEIGHT, default=None, metavar="W", help="the temporal weight")
    parser.add_argument("--low-pass-alpha", type=_FRACTION, default=None, metavar="A", help="output filter (1: none)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=retarget, writes_files=True)
