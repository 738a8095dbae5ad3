"""A population of independently seeded training runs in one process.

``python scripts/train.py population=N`` trains N predictor + controller pairs, member i
with seed ``cfg.seed + i``, and reports the spread of every metric across the seeds.
Member i's numbers are those of ``python scripts/train.py seed=<cfg.seed + i>`` (same
code path, same generators, same float operations), so a population is a seed study
whose rows can each be reproduced alone.

Layout of the run dir::

    members/<i>/            member i's own run dir (metrics.json, checkpoints/, predictor.pt,
                            controller.pt, rollout.npz; figures/ only for member 0)
    predictor.pt            member 0's models (what evaluate.py / export.py load)
    controller.pt
    rollout.npz
    population_models.pt    {"seeds": [...], "predictor": [state_dict...], "controller": [...]}
    metrics.json            member 0's metrics, plus population.size, population.seeds,
                            population.<metric>.mean|std|min|max and population.per_seed

Resume (``resume=<run dir>``) reloads finished members and continues an interrupted one
from its stage checkpoints. The members run one after another (see
the README (Populations of seeds) for why the stages are not batched across members).
"""
from __future__ import annotations

import math
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from .checkpoint import atomic_write_bytes, load_checkpoint, write_json

__all__ = ["run_population", "summarise"]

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
        out[f"population.{k}.mean"] = float(a.mean())
        out[f"population.{k}.std"] = float(a.std())
        out[f"population.{k}.min"] = float(a.min())
        out[f"population.{k}.max"] = float(a.max())
    return out


def run_population(parts, cfg: dict, out_dir, resume: bool = False) -> dict:
    """Train ``cfg['population']`` members (seeds cfg.seed + i), write the population's
    outputs and return its metrics (see the module docstring)."""
    from .pipeline import run_single

    out = Path(out_dir)
    n = int(cfg["population"])
    seeds = [int(cfg["seed"]) + i for i in range(n)]
    t0 = time.perf_counter()
    per_seed: list[dict] = []
    metrics: dict = {"seed": seeds[0], "status": "ok", "population.size": n, "population.seeds": seeds}
    try:
        for i, s in enumerate(seeds):
            mcfg = dict(cfg, seed=s, population=1)
            if i > 0:
                mcfg["figures"] = False  # figures of member 0 only (3 s each)
            mdir = out / "members" / str(i)
            m = run_single(parts, mcfg, mdir, resume=resume and (mdir / "checkpoints").is_dir())
            per_seed.append(m)
    except Exception as e:
        metrics.update({"status": "diverged" if type(e).__name__ == "Diverged" else "error", "population.failed_member": len(per_seed),
                        "error": f"{type(e).__name__}: {e}"})
        metrics["population.per_seed"] = per_seed
        write_json(out / "metrics.json", metrics)
        raise
    m0 = out / "members" / "0"
    for name in ("predictor.pt", "controller.pt", "rollout.npz"):
        shutil.copyfile(m0 / name, out / name)
    if (m0 / "figures").is_dir():
        shutil.copytree(m0 / "figures", out / "figures", dirs_exist_ok=True)
    models = {"seeds": seeds, "predictor": [], "controller": []}
    for i in range(n):
        for kind in ("predictor", "controller"):
            models[kind].append(load_checkpoint(out / "members" / str(i) / f"{kind}.pt"))
    import io

    buf = io.BytesIO()
    torch.save(models, buf)
    atomic_write_bytes(out / "population_models.pt", buf.getvalue())

    metrics.update({k: v for k, v in per_seed[0].items() if k not in ("seed",)})
    metrics["status"] = "ok" if all(m.get("status") == "ok" for m in per_seed) else "diverged"
    metrics.update(summarise(per_seed))
    metrics["population.per_seed"] = per_seed
    metrics["timing_s.population_total"] = time.perf_counter() - t0
    metrics["timing_s.total"] = metrics["timing_s.population_total"]
    if not math.isfinite(metrics.get("tracking.mse", float("nan"))):
        metrics["status"] = "diverged"
    write_json(out / "metrics.json", metrics)
    return metrics
