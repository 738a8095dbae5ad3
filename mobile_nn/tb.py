"""TensorBoard helpers: prefixed scalars, figures, and hparams in the run's own log dir."""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path

__all__ = ["Logger", "flat_hparams"]


def flat_hparams(cfg: dict, prefix: str = "") -> dict:
    """Flatten a nested config to scalar hparams (lists become strings)."""
    out = {}
    for k, v in cfg.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flat_hparams(v, key + "."))
        elif isinstance(v, (bool, int, float, str)):
            out[key] = v
        elif v is None:
            out[key] = "null"
        else:
            out[key] = str(v)
    return out


class Logger:
    """Thin wrapper over SummaryWriter writing into ``log_dir`` (None disables it).

    The writer (tensorboard's import, ~0.2 s) is made on a background thread, so a run's
    first stage starts without waiting for it; scalars logged before it is ready are kept,
    with their wall times, and written in order once it is. Only the calling thread writes.
    """

    def __init__(self, log_dir: str | Path | None):
        self.writer = None
        self._pending: list[tuple[str, float, int, float]] = []
        self._error: BaseException | None = None
        self._thread = None
        if log_dir is not None:
            self._thread = threading.Thread(target=self._open, args=(str(log_dir),), daemon=True,
                                            name="tensorboard-writer")
            self._thread.start()

    def _open(self, log_dir: str) -> None:
        try:
            # imported here: tensorboard's protobufs are not needed without a log dir
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir)
        except BaseException as e:  # re-raised on the caller's thread by _ready
            self._error = e

    def _ready(self, wait: bool) -> bool:
        """Whether the writer can be used now (``wait``: block until it can); flushes
        what was logged before it was."""
        if self._thread is not None:
            if not wait and self._thread.is_alive():
                return False
            self._thread.join()
            self._thread = None
            if self._error is not None:
                raise self._error
            for tag, value, step, wall in self._pending:
                self.writer.add_scalar(tag, value, step, walltime=wall)
            self._pending = []
        return self.writer is not None

    def scalar(self, tag: str, value: float, step: int) -> None:
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            return
        if self._thread is not None and not self._ready(wait=False):
            self._pending.append((tag, float(value), int(step), time.time()))
        elif self.writer is not None:
            self.writer.add_scalar(tag, value, step)

    def figure(self, tag: str, fig) -> None:
        if self._ready(wait=True):
            self.writer.add_figure(tag, fig, close=False)

    def hparams(self, hp: dict, metrics: dict) -> None:
        """Write the HParams summaries into this writer's own directory (not a sub-run,
        which is what ``SummaryWriter.add_hparams`` would create), so sweep members line up
        in the HParams tab."""
        if not self._ready(wait=True):
            return
        from torch.utils.tensorboard.summary import hparams

        metrics = {k: v for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(v)}
        exp, ssi, sei = hparams(hp, metrics)
        fw = self.writer._get_file_writer()
        for s in (exp, ssi, sei):
            fw.add_summary(s)
        for k, v in metrics.items():
            self.writer.add_scalar(k, v, 0)

    def close(self) -> None:
        if self._ready(wait=True):
            self.writer.flush()
            self.writer.close()
