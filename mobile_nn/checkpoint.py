"""Atomic writes and safe (weights-only) loading of checkpoints and result files."""
from __future__ import annotations

import io
import json
import os
import pickle
import signal
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .errors import CheckpointError

_UMASK = os.umask(0)
os.umask(_UMASK)

__all__ = ["atomic_write_bytes", "write_json", "save_checkpoint", "load_checkpoint", "save_npz"]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write to a temp file in the same folder, fsync, then ``os.replace``: a reader (or a
    crash) sees the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file normal permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, allow_nan=True) + "\n").encode())


def save_npz(path, **arrays) -> None:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    atomic_write_bytes(path, buf.getvalue())


def checkpoint_payload(model: torch.nn.Module, extra: dict | None = None) -> dict:
    """What :func:`save_checkpoint` writes: the state dict (copied) plus plain-type
    metadata (``model.metadata()``) and ``extra``."""
    payload = {"state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
               "metadata": model.metadata() if hasattr(model, "metadata") else {}}
    if extra:
        payload.update(extra)
    return payload


def save_checkpoint(path, model: torch.nn.Module, extra: dict | None = None) -> None:
    """:func:`checkpoint_payload`, written atomically."""
    buf = io.BytesIO()
    torch.save(checkpoint_payload(model, extra), buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path) -> dict:
    """Load with ``weights_only=True``: tensors and plain types only, never code."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's message spans several lines and advises weights_only=False; report only
        # the line that says what the file asked for (e.g. "unsupported GLOBAL posix.system")
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        why = next((ln for ln in lines if "GLOBAL" in ln or "nsupported" in ln), None) or next(
            (ln for ln in lines if not ln.startswith("Weights only load failed")), type(e).__name__)
        raise CheckpointError(f"refused to load {path}: not a weights-only checkpoint, it would run code "
                              f"or build objects on load ({why.rstrip('.')}); it was not loaded") from None
    except Exception as e:  # truncated, empty or foreign file
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        why = f"{type(e).__name__}: {lines[0]}" if lines else f"{type(e).__name__} (empty or truncated file)"
        raise CheckpointError(f"cannot read checkpoint {path}: {why}") from None
    if not isinstance(payload, dict) or not isinstance(payload.get("state_dict"), dict):
        raise CheckpointError(f"{path} is not a mobile-nn checkpoint (no state_dict)")
    return payload


def load_into(model: torch.nn.Module, payload: dict, path="checkpoint") -> None:
    """Copy a loaded state dict into ``model``, naming any shape or key mismatch."""
    sd = payload.get("state_dict") if isinstance(payload, dict) else None
    if not isinstance(sd, dict):
        raise CheckpointError(f"{path} is not a mobile-nn checkpoint (no state_dict)")
    own = model.state_dict()
    missing, unexpected = sorted(set(own) - set(sd)), sorted(set(sd) - set(own))
    if missing or unexpected:
        raise CheckpointError(f"{path} does not fit the model: missing {missing}, unexpected {unexpected}")
    not_tensors = sorted(k for k, v in sd.items() if not isinstance(v, torch.Tensor))
    if not_tensors:
        raise CheckpointError(f"{path} does not fit the model: {', '.join(not_tensors)} not tensors")
    bad = [f"{k} has shape {tuple(v.shape)} in the file but {tuple(own[k].shape)} in the config"
           for k, v in sd.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        raise CheckpointError(f"{path} does not fit the model: {'; '.join(bad)}")
    model.load_state_dict(sd)


class StageCheckpoint:
    """Crash-safe progress of one training stage: model and optimiser state, the epoch,
    the MSE history and best-so-far weights, and torch's RNG state, written atomically
    every ``every`` epochs and when the stage finishes. ``resume=True`` continues from
    what is on disk.

    Args:
        path: the stage's checkpoint file.
        every: epochs between writes (0: only at the end of the stage).
        resume: read an existing checkpoint before training.
        kill_after: fault injection for tests: SIGKILL this process right after the
            checkpoint of this epoch is written (None: off)."""

    def __init__(self, path, every: int = 25, resume: bool = False, kill_after: int | None = None):
        self.path, self.every, self.resume, self.kill_after = Path(path), int(every), resume, kill_after

    def load(self) -> dict | None:
        return load_checkpoint(self.path) if self.resume and self.path.is_file() else None

    def restore(self, model, opt, res) -> int:
        """Load saved progress into model/optimizer/result; return the first epoch to run."""
        st = self.load()
        if st is None:
            return 0
        model.load_state_dict(st["state_dict"])
        if opt is not None and st.get("optimizer") is not None:
            opt.load_state_dict(st["optimizer"])
        res.history = [list(h) for h in st["history"]]
        res.model_history = [list(h) for h in st.get("model_history", [])] or res.model_history
        res.best_mse, res.best_epoch = list(st["best_mse"]), list(st["best_epoch"])
        res.best_state = st.get("best_state")
        if st.get("rng") is not None:
            torch.set_rng_state(st["rng"])
        return int(st["epoch"]) + 1

    def save(self, epoch: int, model, opt, res, done: bool = False) -> None:
        save_checkpoint(self.path, model, {
            "optimizer": None if opt is None else opt.state_dict(), "epoch": int(epoch),
            "history": [[float(v) for v in h] for h in res.history],
            "best_mse": [float(v) for v in res.best_mse], "best_epoch": [int(v) for v in res.best_epoch],
            "best_state": res.best_state, "done": bool(done), "rng": torch.get_rng_state(),
            "model_history": [[float(v) for v in h] for h in res.model_history]})

    def after_epoch(self, epoch: int, model, opt, res) -> None:
        if self.every > 0 and (epoch + 1) % self.every == 0:
            self.save(epoch, model, opt, res)
            if self.kill_after is not None and epoch >= self.kill_after:
                os.kill(os.getpid(), signal.SIGKILL)
