"""Summaries of a population of seeds (``population=N``; the run itself is
:func:`mobile_nn.pipeline.run_training`, batched over the members)."""
from __future__ import annotations

import numpy as np

__all__ = ["summarise"]

#: metric prefixes summarised across the population
PREFIXES = ("tracking.", "predictor.", "controller.")


def summarise(per_seed: list[dict]) -> dict:
    """``population.<key>.mean|std|min|max`` for every finite-valued numeric metric that
    starts with one of :data:`PREFIXES` (std is the population std, ddof=0)."""
    out: dict = {}
    keys = sorted({k for m in per_seed for k in m if k.startswith(PREFIXES)})
    for k in keys:
        vals = [m.get(k) for m in per_seed]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            continue
        a = np.asarray(vals, dtype=np.float64)
        for stat in ("mean", "std", "min", "max"):
            out[f"population.{k}.{stat}"] = float(getattr(a, stat)())
    return out
