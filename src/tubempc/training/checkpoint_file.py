"""Resumable training, what: the state of the training loop between two epochs and its file.

The file is safetensors (the weights, the best epoch's weights, Adam's moments and step counts,
the torch RNG states as bytes) with a JSON header (epochs done, best epoch and loss, the loss
history, the key): loading it executes no code. The key is a hash of the standardised training
and validation data, the configuration, the torch version and thread count: a checkpoint of
anything else is ignored (logged) and overwritten. Written to a temporary file beside it and
renamed over it: a reader never sees a partial checkpoint.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from tubempc.learning.config import TrainingConfig
from tubempc.training.checkpoint import Checkpointing

logger = logging.getLogger(__name__)

FORMAT = "tubempc-training-checkpoint/1"
HEADER_KEY = "tubempc.checkpoint"
_ADAM_STATE = ("step", "exp_avg", "exp_avg_sq")


@dataclass(frozen=True, eq=False)
class TrainingState:
    """Everything the training loop carries from one epoch to the next."""

    next_epoch: int  # epochs done (0-based index of the next one)
    finished: bool  # the loop ended (every epoch run, or stopped early)
    params: tuple[torch.Tensor, ...]  # the model's parameters now, in `parameters()` order
    best: tuple[torch.Tensor, ...]  # ... at the best-validation epoch
    adam: tuple[dict[str, torch.Tensor], ...]  # Adam's state per parameter (_ADAM_STATE)
    shuffle_rng: torch.Tensor  # (uint8) state of the shuffling generator
    torch_rng: torch.Tensor  # (uint8) state of torch's (forked) global generator
    train_loss: tuple[float, ...]
    val_loss: tuple[float, ...]
    best_val: float
    best_epoch: int

    @classmethod
    def capture(cls, next_epoch: int, finished: bool, model: torch.nn.Module,
                optimiser: torch.optim.Optimizer, shuffle: torch.Generator,
                best: Sequence[torch.Tensor], train_loss: Sequence[float],
                val_loss: Sequence[float], best_val: float, best_epoch: int) -> TrainingState:
        """A copy of the loop's state (tensors cloned: training on changes nothing here)."""
        state = optimiser.state_dict()["state"]
        adam = tuple({k: state[i][k].detach().clone() for k in _ADAM_STATE} if i in state
                     else {} for i in range(len(list(model.parameters()))))
        return cls(next_epoch, finished, tuple(p.detach().clone() for p in model.parameters()),
                   tuple(best), adam, shuffle.get_state(), torch.get_rng_state(),
                   tuple(train_loss), tuple(val_loss), best_val, best_epoch)

    def restore(self, model: torch.nn.Module, optimiser: torch.optim.Optimizer,
                shuffle: torch.Generator) -> None:
        """Put the state into a freshly built `model`, its `optimiser` and `shuffle`."""
        with torch.no_grad():
            for p, saved in zip(model.parameters(), self.params, strict=True):
                p.copy_(saved)
        sd = optimiser.state_dict()
        sd["state"] = {i: dict(s) for i, s in enumerate(self.adam) if s}
        optimiser.load_state_dict(sd)
        shuffle.set_state(self.shuffle_rng)
        torch.set_rng_state(self.torch_rng)

    def fits(self, model: torch.nn.Module) -> bool:
        """Whether every tensor has the shape and dtype `model` needs."""
        shapes = [p.shape for p in model.parameters()]
        return (len(self.params) == len(self.best) == len(self.adam) == len(shapes)
                and all(t.shape == s and t.dtype == torch.float32
                        for ts in (self.params, self.best)
                        for t, s in zip(ts, shapes, strict=True))
                and all(not a or (set(a) == set(_ADAM_STATE) and a["step"].shape == ()
                                  and a["exp_avg"].shape == s
                                  and a["exp_avg_sq"].shape == s)
                        for a, s in zip(self.adam, shapes, strict=True))
                and self.shuffle_rng.dtype == self.torch_rng.dtype == torch.uint8
                and self.torch_rng.shape == torch.get_rng_state().shape
                and len(self.train_loss) == len(self.val_loss) == self.next_epoch >= 1
                and 0 <= self.best_epoch < self.next_epoch)


def training_key(tensors: Sequence[torch.Tensor], config: TrainingConfig) -> str:
    """SHA-256 of what determines a run: the data `tensors`, `config`, the torch version and
    thread count (the arithmetic depends on both) and the checkpoint format."""
    h = hashlib.sha256(json.dumps([FORMAT, dataclasses.asdict(config), torch.__version__,
                                   torch.get_num_threads()]).encode())
    for t in tensors:
        h.update(str(tuple(t.shape)).encode())
        h.update(t.contiguous().numpy().tobytes())
    return h.hexdigest()


def save_state(checkpoint: Checkpointing, key: str, state: TrainingState) -> None:
    """Write `state` under `key`: to a temporary file beside the checkpoint, then renamed over
    it (a reader never sees a partial file; the temporary file is removed on any exception,
    including a Ctrl-C or, under `sigterm_interrupts`, a SIGTERM)."""
    tensors: dict[str, torch.Tensor] = {"shuffle_rng": state.shuffle_rng,
                                        "torch_rng": state.torch_rng}
    for i, (p, b, a) in enumerate(zip(state.params, state.best, state.adam, strict=True)):
        tensors[f"params.{i}"], tensors[f"best.{i}"] = p, b
        tensors.update({f"adam.{i}.{k}": v for k, v in a.items()})
    header = {"format": FORMAT, "key": key, "next_epoch": state.next_epoch,
              "finished": state.finished, "train_loss": list(state.train_loss),
              "val_loss": list(state.val_loss), "best_val": state.best_val,
              "best_epoch": state.best_epoch}
    path = checkpoint.path
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    os.close(fd)
    try:
        save_file({k: v.contiguous() for k, v in tensors.items()}, tmp,
                  {HEADER_KEY: json.dumps(header, allow_nan=False)})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_state(checkpoint: Checkpointing, key: str, model: torch.nn.Module
               ) -> TrainingState | None:
    """The state saved under `key` for a model shaped like `model`, or None (logged) if there
    is no checkpoint, it is unreadable, or it is of other data, configuration or torch set-up.
    Temporary files of killed writes are removed first."""
    path = checkpoint.path
    checkpoint.remove_partial()
    if not path.exists():
        return None
    try:
        with safe_open(str(path), framework="pt") as f:
            header = json.loads((f.metadata() or {})[HEADER_KEY])
            if header.get("format") != FORMAT or header.get("key") != key:
                logger.info("training checkpoint %s is of other data, configuration or torch "
                            "set-up: ignored (it will be overwritten)", path)
                return None
            t = {k: f.get_tensor(k) for k in f.keys()}
        n = sum(k.startswith("params.") for k in t)
        state = TrainingState(
            int(header["next_epoch"]), bool(header["finished"]),
            tuple(t[f"params.{i}"] for i in range(n)), tuple(t[f"best.{i}"] for i in range(n)),
            tuple({k: t[f"adam.{i}.{k}"] for k in _ADAM_STATE if f"adam.{i}.{k}" in t}
                  for i in range(n)),
            t["shuffle_rng"], t["torch_rng"], tuple(float(v) for v in header["train_loss"]),
            tuple(float(v) for v in header["val_loss"]), float(header["best_val"]),
            int(header["best_epoch"]))
    except (OSError, SafetensorError, ValueError, KeyError, TypeError) as exc:
        logger.warning("training checkpoint %s is unreadable (%s): ignored", path, exc)
        return None
    if not state.fits(model):
        logger.warning("training checkpoint %s does not fit the network: ignored", path)
        return None
    logger.info("resuming training from %s after epoch %d", path, state.next_epoch)
    return state
