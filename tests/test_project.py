"""The project's own promises: the README's commands, CI, lint."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    lines = (ROOT / "README.md").read_text().splitlines()
    return [line.strip() for line in lines if line.strip().startswith("python3 -m venv .venv")]


def test_readme_commands_install_then_reproduce_or_test_and_ci_runs_the_test_one():
    commands = readme_commands()
    assert all(".venv/bin/pip install" in command for command in commands), commands
    assert any(command.endswith("fingerik reproduce --out results") for command in commands), commands
    tests = [command for command in commands if command.endswith(".venv/bin/python -m pytest -q")]
    assert tests, commands  # the whole suite, the slow tests too: nothing deselected on the command line
    ci_script = (ROOT / ".ci" / "run").read_text()
    assert any(command in ci_script.splitlines() for command in tests)
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    options = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert "-m" not in options["addopts"].split() and "slow" not in options["addopts"]  # nor by default


def test_public_names_import():
    import fingerik_torch

    missing = [name for name in fingerik_torch.__all__ if not hasattr(fingerik_torch, name)]
    assert not missing


@pytest.mark.skipif(shutil.which("ruff", path=str(Path(sys.executable).parent)) is None, reason="ruff not installed")
def test_ruff_clean():
    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent))
    result = subprocess.run([ruff, "check", str(ROOT)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout


def test_readme_quickstart_runs():
    text = (ROOT / "README.md").read_text()
    code = text.split("## Quickstart", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    exec(compile(code, "README.md quickstart", "exec"), {})
