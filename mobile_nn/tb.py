"""TensorBoard helpers: prefixed scalars, figures, and hparams in the run's own log dir."""
from __future__ import annotations

import math
import struct
from pathlib import Path

__all__ = ["Logger", "flat_hparams"]


def flat_hparams(cfg: dict, prefix: str = "") -> dict:
    """Flatten a nested config to scalar hparams (lists become strings)."""
    out = {}
    for k, v in cfg.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flat_hparams(v, key + "."))
        else:
            out[key] = v if isinstance(v, (bool, int, float, str)) else "null" if v is None else str(v)
    return out


class Logger:
    """Thin wrapper over SummaryWriter writing into ``log_dir`` (None disables it)."""

    def __init__(self, log_dir: str | Path | None):
        # imported here: tensorboard's protobufs are not needed without a log dir
        from torch.utils.tensorboard import SummaryWriter

        self.writer = None if log_dir is None else SummaryWriter(str(log_dir))

    def scalar(self, tag: str, value: float, step: int) -> None:
        if self.writer is not None and isinstance(value, (int, float)) and math.isfinite(value):
            self.writer.add_scalar(tag, value, step)

    def png(self, tag: str, png: bytes) -> None:
        """A figure already rendered to PNG (as saved beside the run), stored as those very
        bytes: not drawn, decoded or encoded again."""
        if self.writer is not None:
            from tensorboard.compat.proto.summary_pb2 import Summary

            width, height = struct.unpack(">II", png[16:24])  # the IHDR chunk that opens every PNG
            image = Summary.Image(height=height, width=width, colorspace=4, encoded_image_string=png)
            self.writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]))

    def hparams(self, hp: dict, metrics: dict) -> None:
        """Write the HParams summaries into this writer's own directory (not a sub-run,
        which is what ``SummaryWriter.add_hparams`` would create), so sweep members line up
        in the HParams tab. The tab reads each metric's value from the scalar of that tag,
        which the caller logs (once) with :meth:`scalar`."""
        if self.writer is None:
            return
        from torch.utils.tensorboard.summary import hparams

        metrics = {k: v for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(v)}
        exp, ssi, sei = hparams(hp, metrics)
        fw = self.writer._get_file_writer()
        for s in (exp, ssi, sei):
            fw.add_summary(s)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.flush()
            self.writer.close()
