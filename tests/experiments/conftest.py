"""One `reproduce --quick` for the session: the tests that need a finished quick run read it or
start from a copy of it (their own stages are then reused, so each pays only for what it
changes)."""

import shutil

import pytest

from tubempc.experiments.cli import main


@pytest.fixture(scope="session")
def quick_reproduction(tmp_path_factory):
    """The folder of a finished `tubempc reproduce --quick` (read it; copy it to change it)."""
    out = tmp_path_factory.mktemp("reproduction")
    assert main(["reproduce", "--quick", "--out", str(out)]) == 0
    return out


@pytest.fixture
def quick_reproduction_copy(quick_reproduction, tmp_path):
    """A private copy of the quick run's folder, with its stages."""
    out = tmp_path / "run"
    shutil.copytree(quick_reproduction, out)
    return out
