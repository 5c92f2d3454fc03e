"""Resumable training, where and when: `train_residual_model` with a `Checkpointing` writes
its whole state between two epochs to one file (`training.checkpoint_file`) every
`every_epochs` epochs or `every_seconds` seconds, whichever comes first, and once more when the
loop ends, so that a rerun with the same inputs resumes where the last one stopped and ends with
the same model, bit for bit. The caller removes the file (`Checkpointing.remove`) once the model
is safely written. Torch-free (the CLI reads the defaults).
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from tubempc.errors import require

EVERY_EPOCHS = 25  # default: a checkpoint at least every this many epochs ...
EVERY_SECONDS = 30.0  # [s] ... and at least this often


@dataclass(frozen=True)
class Checkpointing:
    """Where the checkpoint lives and how often it is written."""

    path: Path  # the checkpoint file (safetensors)
    every_epochs: int = EVERY_EPOCHS  # [epochs] written after this many epochs since the last
    every_seconds: float = EVERY_SECONDS  # [s] ... or once this long has passed since it

    def __post_init__(self) -> None:
        require(isinstance(self.path, str | os.PathLike), "checkpoint",
                f"must be a path, got {self.path!r}")
        object.__setattr__(self, "path", Path(self.path))
        require(isinstance(self.every_epochs, int) and not isinstance(self.every_epochs, bool)
                and self.every_epochs >= 1, "every_epochs",
                f"must be a positive integer, got {self.every_epochs!r}")
        require(isinstance(self.every_seconds, int | float)
                and not isinstance(self.every_seconds, bool)
                and math.isfinite(self.every_seconds) and self.every_seconds > 0,
                "every_seconds", f"must be a finite positive number, got {self.every_seconds!r}")

    def due(self, epochs_since: int, seconds_since: float) -> bool:
        """Whether a checkpoint is due `epochs_since` epochs and `seconds_since` [s] after the
        last one (or the start)."""
        return epochs_since >= self.every_epochs or seconds_since >= self.every_seconds

    def remove_partial(self) -> None:
        """Delete the temporary files that killed writes left beside the checkpoint."""
        for stale in self.path.parent.glob(f".{self.path.name}.*.part"):
            stale.unlink(missing_ok=True)

    def remove(self) -> None:
        """Delete the checkpoint and any temporary file a killed write left beside it."""
        self.remove_partial()
        self.path.unlink(missing_ok=True)


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """While in the block, SIGTERM raises `KeyboardInterrupt` as Ctrl-C does, so that a
    checkpoint being written is abandoned and its temporary file removed (the last complete
    checkpoint stays); only in the main thread and where SIGTERM has its default action (a
    handler someone else installed is left alone)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL):
        yield
        return

    def _interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
