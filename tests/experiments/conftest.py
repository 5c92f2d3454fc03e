"""One `reproduce --quick` for the session: the tests that need a finished quick run read it or
start from a copy of it (their own stages are then reused, so each pays only for what it
changes). On several processes (pytest-xdist) the first to need it builds it under a file lock
in the session's shared folder, and the others read that one."""

import os
import shutil

import pytest
from filelock import FileLock

from tubempc.experiments.cli import main


@pytest.fixture(scope="session")
def quick_reproduction(tmp_path_factory):
    """The folder of a finished `tubempc reproduce --quick` (read it; copy it to change it)."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:  # one process: its own folder
        out = tmp_path_factory.mktemp("reproduction")
        assert main(["reproduce", "--quick", "--out", str(out)]) == 0
        return out
    shared = tmp_path_factory.getbasetemp().parent  # this session's, common to its workers
    out = shared / "quick-reproduction"
    with FileLock(str(shared / "quick-reproduction.lock")):
        if not (out / "results.json").is_file():  # written last, atomically
            assert main(["reproduce", "--quick", "--out", str(out)]) == 0
    return out


@pytest.fixture
def quick_reproduction_copy(quick_reproduction, tmp_path):
    """A private copy of the quick run's folder, with its stages."""
    out = tmp_path / "run"
    shutil.copytree(quick_reproduction, out)
    return out
