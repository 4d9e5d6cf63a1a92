"""The job of ``fingerik solve``: a file of fingertip targets solved with a named model, streamed in chunks.

Targets come from ``.npy`` (read through a memory map) or ``.csv`` (read a chunk of lines at a time, an
optional header line skipped), so a file larger than memory is solved chunk by chunk:

* ``N x 2`` (x, y) in metres: a planar finger, the paper's preset (``index``, ``middle``, ``ring``,
  ``little``: ``CoupledFinger``) or a URDF finger file (``load_urdf``);
* ``N x T x 3`` (``.npy``) or ``N x 3T`` (x, y, z of each tip in turn): a hand, a bundled model or a URDF
  file (``load_hand``, ``--tips`` choosing and ordering the T tip links; one link chooses the finger
  of a URDF hand for N x 2 targets).

The outputs go to ``--out`` as ``.npy`` (written through memory maps) or one ``results.csv``: the
joints ``(N, D)``, the worst tip error ``(N,)`` in metres, each tip's error ``(N, T)`` (hands) and the
status ``(N,)`` (int8 codes of ``Status``, ``status.txt`` names them; the CSV spells them), all of them
or none (see ``run_solve``). Any problem with the inputs raises ``SolveInputError`` with a one-line
message naming the file.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch

from ..finger import CoupledFinger
from ..output import OutputFiles, Progress, output_files, prepare_output_dir
from ..result import IKResult
from ..solve.dls import solve_dls
from ..solve.exact import solve_exact
from ..spec import PRESETS
from ..status import Status
from ..tree.protocol import KinematicModel, has_closed_forms

__all__ = ["SolveInputError", "SolveJob", "SolveSummary", "run_solve"]

SUFFIXES = (".npy", ".csv")
_OPTION_OF_ARGUMENT = {"tip_link=": "--tips LINK", "tip_link ": "--tips "}  # the loaders' words, the command's


class SolveInputError(ValueError):
    """A bad targets file, model or option; the message is one line."""


@dataclass
class SolveJob:
    """What ``fingerik solve`` was asked to do."""

    model: str
    targets: Path
    out: Path
    tips: Sequence[str] | None = None
    output_format: str | None = None  # "npy" or "csv"; None: the targets' format
    chunk: int = 65_536
    restarts: int | None = None  # None: solve_dls's default
    tolerance: float | None = None
    dtype: torch.dtype = torch.float64
    solver: str = "dls"
    weights: Sequence[float] | None = None
    progress: bool = True


# reading ------------------------------------------------------------------------------------------
class _Targets:
    """Rows of a targets file: ``count``, ``width`` (numbers per row) and ``chunks(size)`` of float64 arrays."""

    def __init__(self, path: Path) -> None:
        if path.suffix.lower() not in SUFFIXES:
            raise SolveInputError(f"{path}: targets must be a .npy or .csv file, got {path.suffix or 'no suffix'!r}")
        if not path.is_file():
            raise SolveInputError(f"{path}: no such file")
        self.path = path
        self.csv = path.suffix.lower() == ".csv"
        self._array: np.ndarray | None  # the .npy file's rows, None for a CSV file (read row by row)
        self.count, self.width, self.shape, self._array, self._header = self._csv() if self.csv else self._npy()

    def _npy(self) -> tuple[int, int, tuple[int, ...], np.ndarray, bool]:
        try:
            array = np.load(self.path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as error:
            raise SolveInputError(f"{self.path}: not a readable .npy array ({error})") from None
        if not isinstance(array, np.ndarray) or array.dtype.kind not in "fiu":
            kind = getattr(array, "dtype", type(array).__name__)
            raise SolveInputError(f"{self.path}: expected an array of numbers, got {kind}")
        if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[-1] != 3):
            raise SolveInputError(
                f"{self.path}: expected targets N x 2 (a finger), N x T x 3 or N x 3T (a hand), got {array.shape}"
            )
        return array.shape[0], math.prod(array.shape[1:]), tuple(array.shape[1:]), array, False

    def _csv(self) -> tuple[int, int, tuple[int, ...], None, bool]:
        try:
            with self.path.open("r", encoding="utf-8") as file:
                first = file.readline()
                header = bool(first.strip()) and not any(map(_number, first.split(",")))
                if header:
                    first = file.readline()
                width = len(first.split(",")) if first.strip() else 0
                count = (1 if first.strip() else 0) + sum(1 for line in file if line.strip())
        except (OSError, UnicodeDecodeError) as error:
            raise SolveInputError(f"{self.path}: cannot read the file ({error})") from None
        if not count:
            raise SolveInputError(f"{self.path}: no targets in the file (expected rows of x, y[, z, ...] numbers)")
        return count, width, (width,), None, header

    def chunks(self, size: int) -> Iterator[np.ndarray]:
        """``(n, width)`` float64 arrays of consecutive rows, n <= ``size``."""
        if self._array is not None:  # a .npy file, memory-mapped
            for start in range(0, self.count, size):
                yield np.array(self._array[start : start + size], dtype=np.float64).reshape(-1, self.width)
            return
        with self.path.open("r", encoding="utf-8") as file:
            if self._header:
                file.readline()
            lines = (line for line in file if line.strip())
            row = 1 + self._header
            while True:
                block = list(itertools.islice(lines, size))
                if not block:
                    return
                yield self._parse(block, row)
                row += len(block)

    def _parse(self, lines: list[str], first_row: int) -> np.ndarray:
        values = np.empty((len(lines), self.width), dtype=np.float64)
        for index, line in enumerate(lines):
            fields = line.split(",")
            if len(fields) != self.width:
                raise SolveInputError(
                    f"{self.path}: line {first_row + index} has {len(fields)} values, expected {self.width}"
                )
            try:
                values[index] = [float(text) for text in fields]
            except ValueError:
                raise SolveInputError(
                    f"{self.path}: line {first_row + index} is not numbers: {line.strip()[:60]!r}"
                ) from None
        return values


def _number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# the model ----------------------------------------------------------------------------------------
@dataclass
class _Model:
    model: KinematicModel
    joint_names: tuple[str, ...]
    tip_names: tuple[str, ...]

    @property
    def planar(self) -> bool:
        """The paper's finger (``CoupledFinger``: targets N x 2), else a tree (N x 3 T)."""
        return has_closed_forms(self.model)


def _load_model(job: SolveJob, targets: _Targets) -> _Model:
    from ..urdf import load_hand, load_urdf

    planar = targets.shape == (2,)  # N x 2
    try:
        if planar:
            if job.model.lower() in PRESETS:
                if job.tips:
                    raise SolveInputError(f"--tips: the paper's {job.model} finger has one tip; --tips is for URDFs")
                return _Model(CoupledFinger(job.model), ("theta1", "theta2"), ("tip",))
            if job.tips and len(job.tips) != 1:
                raise SolveInputError(f"--tips: N x 2 targets are for one planar finger; name one tip, got {job.tips}")
            finger = load_urdf(job.model, tip_link=job.tips[0] if job.tips else None)
            return _Model(finger, ("theta1", "theta2"), ("tip",))
        model = load_hand(job.model, tips=job.tips)
    except SolveInputError:
        raise
    except (ValueError, OSError, KeyError) as error:
        message = str(error).replace("\n", " ")
        for argument, option in _OPTION_OF_ARGUMENT.items():
            message = message.replace(argument, option)
        raise SolveInputError(f"cannot load the model {job.model!r}: {message}") from None
    tips = len(model.tip_names)
    if targets.width != 3 * tips:
        raise SolveInputError(
            f"{targets.path}: rows of {targets.width} numbers do not fit {job.model!r}, whose {tips} tips "
            f"{list(model.tip_names)} need {3 * tips} (x, y, z each; N x 2 targets are for a finger; "
            f"`fingerik info {job.model}` prints the columns)"
        )
    if job.solver != "dls":
        raise SolveInputError(f"--solver {job.solver} serves the paper's planar fingers; hands use dls")
    return _Model(model, tuple(model.joint_names), tuple(model.tip_names))


# writing ------------------------------------------------------------------------------------------
class _NpyOutputs:
    """``joints.npy``, ``errors.npy``, ``tip_errors.npy`` (hands) and ``status.npy`` through memory maps."""

    def __init__(self, files: OutputFiles, out: Path, count: int, model: _Model) -> None:
        shapes = {
            "joints": ((count, len(model.joint_names)), np.float64),
            "errors": ((count,), np.float64),
            "status": ((count,), np.int8),
        }
        if model.planar:
            files.remove_at_commit(out / "tip_errors.npy")  # an earlier hand run's, which these outputs replace
        else:
            shapes["tip_errors"] = ((count, len(model.tip_names)), np.float64)
        self.paths = {name: out / f"{name}.npy" for name in shapes}
        self.arrays = {
            name: np.lib.format.open_memmap(files.stage(self.paths[name]), mode="w+", dtype=dtype, shape=shape)
            for name, (shape, dtype) in shapes.items()
        }
        text = "".join(f"{member.value} {member.name}: {member.explanation}\n" for member in Status)
        self.paths["status names"] = files.write(out / "status.txt", lambda file: file.write(text.encode("utf-8")))
        self.row = 0

    def write(self, values: dict[str, np.ndarray]) -> None:
        count = len(values["status"])
        for name, array in self.arrays.items():
            array[self.row : self.row + count] = values[name]
        self.row += count

    def close(self) -> None:
        for array in self.arrays.values():
            array.flush()
        self.arrays.clear()  # the maps are released before the files are renamed


class _CsvOutputs:
    """One ``results.csv``: status name, worst error, each tip's error (hands), the joints."""

    def __init__(self, files: OutputFiles, out: Path, count: int, model: _Model) -> None:
        self.paths = {"results": out / "results.csv"}
        self.file: TextIO = files.stage(self.paths["results"]).open("w", encoding="utf-8", newline="")
        self.planar = model.planar
        tips = [] if model.planar else [f"error_{name}" for name in model.tip_names]
        self.file.write(",".join(["status", "error", *tips, *model.joint_names]) + "\n")

    def write(self, values: dict[str, np.ndarray]) -> None:
        names = [Status(int(code)).name for code in values["status"]]
        columns = [values["errors"][:, None]] + ([] if self.planar else [values["tip_errors"]]) + [values["joints"]]
        numbers = np.concatenate(columns, axis=1)
        self.file.writelines(
            name + "," + ",".join(repr(float(value)) for value in row) + "\n"
            for name, row in zip(names, numbers, strict=True)
        )

    def close(self) -> None:
        self.file.close()


# solving ------------------------------------------------------------------------------------------
@dataclass
class SolveSummary:
    """What a run did: how many targets got each status (every ``Status``, by name), the files written, and
    the millimetre hint of the first chunk that gave one (``""`` if none)."""

    counts: dict[str, int]
    paths: list[Path]
    unit_hint: str = ""

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    @property
    def failed(self) -> int:
        """Targets not SOLVED."""
        return self.total - self.counts[Status.SOLVED.name]

    def line(self) -> str:
        """``SOLVED 298, UNREACHABLE 0, ...``: every status by name."""
        return ", ".join(f"{name} {count:,}" for name, count in self.counts.items())

    def failures(self) -> str:
        """Sentences on the targets not SOLVED: how many, each status's count and meaning, the millimetre hint."""
        reasons = "; ".join(
            f"{name} {count:,}: {Status[name].explanation}"
            for name, count in self.counts.items()
            if count and name != Status.SOLVED.name
        )
        return f"{self.failed:,} of {self.total:,} targets were not solved ({reasons}){self.unit_hint or '.'}"


def _solve_chunk(job: SolveJob, model: _Model, rows: np.ndarray) -> IKResult:
    device = model.model.limits.device
    targets = torch.from_numpy(rows).to(device=device, dtype=job.dtype)
    options: dict[str, Any] = {"tolerance": job.tolerance} if job.tolerance is not None else {}
    if has_closed_forms(model.model) and job.solver == "exact":
        return solve_exact(model.model, targets, **options)
    if model.planar:
        return solve_dls(model.model, targets, restarts=job.restarts, **options)
    targets = targets.reshape(len(rows), len(model.tip_names), 3)
    weights = None if job.weights is None else torch.tensor(job.weights, dtype=job.dtype, device=device)
    return solve_dls(model.model, targets, weights=weights, restarts=job.restarts, **options)


def _values(result: IKResult, planar: bool) -> dict[str, np.ndarray]:
    values = {
        "joints": result.theta.detach().double().cpu().numpy(),
        "errors": result.error.double().cpu().numpy(),
        "status": result.status.cpu().numpy(),
    }
    if not planar and result.tip_error is not None:
        values["tip_errors"] = result.tip_error.double().cpu().numpy()
    return values


def run_solve(job: SolveJob, progress_stream: TextIO | None = None) -> SolveSummary:
    """Solve every target of ``job.targets`` and write the outputs, all of them or none.

    The outputs are written to temporary files beside their destinations and renamed onto them only
    when every chunk was solved and written (``fingerik_torch.output.output_files``): a run that fails part-way
    (a bad line, a full disk) leaves the earlier outputs as they were. An output onto the targets file
    or the model file is refused before anything is written.
    """
    targets = _Targets(job.targets)
    model = _load_model(job, targets)
    if job.weights is not None and (model.planar or len(job.weights) != len(model.tip_names)):
        expected = "none (a finger)" if model.planar else f"{len(model.tip_names)}, one per tip {list(model.tip_names)}"
        raise SolveInputError(f"--weights: got {len(job.weights)} weights, expected {expected}")
    output_format = job.output_format or ("csv" if targets.csv else "npy")
    out = prepare_output_dir(job.out)
    inputs = [job.targets] + ([Path(job.model)] if Path(job.model).is_file() else [])
    summary = SolveSummary(dict.fromkeys((member.name for member in Status), 0), [])
    chunks = math.ceil(targets.count / job.chunk)
    with output_files(inputs) as files:
        outputs = (_CsvOutputs if output_format == "csv" else _NpyOutputs)(files, out, targets.count, model)
        try:
            with Progress(chunks, f"solve {targets.path.name}", stream=progress_stream, enabled=job.progress) as bar:
                for rows in targets.chunks(job.chunk):
                    result = _solve_chunk(job, model, rows)
                    outputs.write(_values(result, model.planar))
                    for name, count in result.counts().items():
                        summary.counts[name] += count
                    summary.unit_hint = summary.unit_hint or result._unit_hint()
                    bar.advance(note=f"{summary.total:,}/{targets.count:,} targets")
        finally:
            outputs.close()
    summary.paths = list(outputs.paths.values())
    return summary
