"""TensorBoard helpers: prefixed scalars, figures, and hparams in the run's own log dir."""
from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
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


def _open_writer(log_dir: str):
    # imported here: tensorboard's protobufs are not needed without a log dir
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(log_dir)


class Logger:
    """Thin wrapper over SummaryWriter writing into ``log_dir`` (None disables it).

    The writer (tensorboard's import, ~0.2 s) is made on a background thread, so a run's
    first stage starts without waiting for it; scalars logged before it is ready are kept,
    with their wall times, and written in order once it is. Only the calling thread writes.
    """

    def __init__(self, log_dir: str | Path | None):
        self.writer = None
        self._pending: list[tuple[str, float, int, float]] = []
        self._opening = None  # the Future of the writer, until it is taken
        if log_dir is not None:
            pool = ThreadPoolExecutor(1, thread_name_prefix="tensorboard-writer")
            self._opening = pool.submit(_open_writer, str(log_dir))
            pool.shutdown(wait=False)

    def _ready(self, wait: bool) -> bool:
        """Whether the writer can be used now (``wait``: block until it can; a failure to
        open it is raised here); flushes what was logged before it was."""
        if self._opening is not None:
            if not wait and not self._opening.done():
                return False
            self.writer, self._opening = self._opening.result(), None
            for tag, value, step, wall in self._pending:
                self.writer.add_scalar(tag, value, step, walltime=wall)
            self._pending = []
        return self.writer is not None

    def scalar(self, tag: str, value: float, step: int) -> None:
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            return
        if self._opening is not None and not self._ready(wait=False):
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
