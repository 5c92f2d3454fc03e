"""The examples run, and the code base is ruff-clean and type-checks."""

import pathlib
import runpy
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_examples_run(capsys):
    for script in sorted((ROOT / "examples").glob("*.py")):
        runpy.run_path(str(script), run_name="__main__")
    assert "RMSE e_y" in capsys.readouterr().out


def test_ruff_check_is_clean():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "src", "tests", "examples",
                           "studies", "benchmarks"],
                          cwd=ROOT, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_example_grids_parse():
    """Every grid under examples/grids is a valid sweep grid (names, options, axes)."""
    from tubempc.experiments.artifacts import read_toml
    from tubempc.experiments.sweep import cases_from_grid

    for grid in sorted((ROOT / "examples" / "grids").glob("*.toml")):
        assert cases_from_grid(read_toml(grid, str(grid)), str(grid)), grid


def test_mypy_is_clean_on_src(tmp_path):
    """The type checker over src, with pyproject's settings (every function annotated, bodies
    checked, no unused ignore)."""
    proc = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
