"""The installed package works on its own: a non-editable install, used from another folder."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

USE_FROM_ELSEWHERE = """
import sys
from pathlib import Path
import fingerik_torch
from fingerik_torch import AmortizedIK
from fingerik_torch.benchmark import main
from fingerik_torch.models import model_names, model_path

assert Path(fingerik_torch.__file__).is_relative_to(sys.argv[1]), fingerik_torch.__file__
assert Path(sys.argv[1], "fingerik_torch", "models", "index.urdf") == model_path("index.urdf")
assert {"index", "middle", "ring", "little", "hand"} <= set(model_names()), model_names()
AmortizedIK.load("index")
argv = ["--suites", "finger", "--n", "8", "--max-n-slow", "8", "--max-n-online", "2", "--online-networks", "2"]
argv += ["--online-max-iterations", "5", "--refine-steps", "1", "--min-seconds", "0", "--max-repeats", "1"]
sys.exit(main([*argv, "--no-memory", "--quiet", "--devices", "cpu"]))
"""


def test_every_package_is_listed_in_pyproject():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(path.parent.relative_to(ROOT).parts) for path in (ROOT / "fingerik_torch").rglob("__init__.py")}
    assert found | {"fingerik_torch.models"} == listed


@pytest.mark.slow
def test_non_editable_install_finds_its_models_weights_and_benchmark(tmp_path):
    source, site = tmp_path / "source", tmp_path / "site"  # a copy: no stale build/ of this checkout gets in
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".*", "build", "results", "*.egg-info", "__pycache__"))
    install = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target", str(site)]
    subprocess.run([*install, str(source)], check=True, capture_output=True, timeout=300)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    environment = {**os.environ, "PYTHONPATH": str(site)}  # ahead of the editable install of this checkout
    result = subprocess.run(
        [sys.executable, "-c", USE_FROM_ELSEWHERE, str(site)],
        cwd=elsewhere,
        env=environment,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "solve_exact" in result.stdout
