"""What the entry points print: a short summary at the end of every run, and other
libraries' logging kept off the console.

Summaries are read back from the files a run wrote (metrics.json, comparison.json), so
they show exactly what was saved. Plain text, no colour codes, at most ~12 lines.

Logging: Hydra sends every logger's records at INFO and above to the console. Records of
other libraries (matplotlib's font cache, tensorboard, absl, ...) below ERROR are dropped
from the console and kept in the run's log file (``<run dir>/<script>.log``);
``hydra.verbose=true`` (or ``hydra.verbose=<logger name>``) shows them again.
"""
from __future__ import annotations

import json
import logging
import math
import os
import platform
import statistics
import sys
import warnings
from pathlib import Path

__all__ = ["reuse_freed_memory", "hold_import_logs", "quiet_console", "job_line", "train_summary", "evaluate_summary",
           "compare_summary"]

#: loggers whose records stay on the console (the project's own and Hydra's)
OWN_LOGGERS = ("mobile_nn", "__main__", "hydra")

# Sweep workers (joblib's, submitit's, SLURM jobs) are fresh interpreters that unpickle the
# task function, which refers to this module by name: let them import it too.
_HERE = str(Path(__file__).resolve().parent)
if _HERE not in os.environ.get("PYTHONPATH", "").split(os.pathsep):
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (os.environ.get("PYTHONPATH"), _HERE) if p)

# The project's joblib preset (conf/hydra/launcher/joblib.yaml) has the plugin's name on
# purpose (`hydra/launcher=joblib` gets n_jobs=2); Hydra warns about that name match in the
# main process and in every worker (which imports this module to unpickle the task function).
warnings.filterwarnings("ignore", message=r"\s*'hydra/launcher/joblib' is validated against ConfigStore schema",
                        category=UserWarning)


#: glibc malloc settings: every block comes from the heap (no mmap, whatever its size: a
#: population's Jacobians pass glibc's 32 MB ceiling of the threshold), and freed heap memory
#: is kept for reuse instead of being handed back to the kernel (docs/performance.md, "Memory")
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": "33554432", "MALLOC_MMAP_MAX_": "0",
              "MALLOC_TRIM_THRESHOLD_": "17179869184", "MALLOC_TOP_PAD_": "536870912"}


def reuse_freed_memory() -> None:
    """Restart this entry point once, at its first line, with :data:`MALLOC_ENV` set.

    By default glibc returns large freed blocks to the kernel, so each Levenberg-Marquardt
    step's tens of MB of Jacobian and intermediates come back as fresh pages that the kernel
    must zero on first touch: about a quarter of the wall time of ``experiment=many_trajectories``.
    glibc reads these settings only when a process starts, hence the restart (the same
    process id, arguments and streams). Only on Linux with glibc; left alone when any of
    them is already set or ``MOBILE_NN_MALLOC=default``."""
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return
    if os.environ.get("MOBILE_NN_MALLOC") == "default" or any(k in os.environ for k in MALLOC_ENV):
        return
    os.environ.update(MALLOC_ENV)
    os.execv(sys.executable, sys.orig_argv)


class _Held(logging.Handler):
    """Records logged while the libraries are imported, before Hydra configures logging
    (Python would print them to stderr); replayed into the run's log by :func:`quiet_console`."""

    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


_held = _Held()


def hold_import_logs() -> None:
    """Call before importing the library: hold what libraries log on import."""
    logging.getLogger().addHandler(_held)


def _keep_on_console(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.ERROR or record.name.split(".")[0] in OWN_LOGGERS


def quiet_console(verbose) -> None:
    """Call first in the Hydra task function, once Hydra has configured logging: keep other
    libraries' records below ERROR off the console handlers (the log file keeps them)
    unless ``verbose`` (Hydra's ``hydra.verbose``) is set, then replay the held records."""
    root = logging.getLogger()
    root.removeHandler(_held)
    if not verbose:
        for h in root.handlers:
            if type(h) is logging.StreamHandler and _keep_on_console not in h.filters:
                h.addFilter(_keep_on_console)
    for record in _held.records:
        logging.getLogger(record.name).handle(record)
    _held.records.clear()


# ---------------------------------------------------------------- summaries
def _shown(path: Path) -> str:
    """``path`` relative to the working directory when it is inside it (copy-pastable)."""
    rel = os.path.relpath(path)
    return rel if not rel.startswith("..") else str(path)


def _load(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _num(v, default: float | None = None) -> float | None:
    """``v`` as a float if it is a finite number, else ``default``."""
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else default


def _e(v) -> str:
    v = _num(v)
    return "-" if v is None else f"{v:.2e}"


def _figures(out: Path, what: str = "") -> list[str]:
    figs = sorted((out / "figures").glob("*.png"))
    return [f"figures{what}: {_shown(out / 'figures')} ({len(figs)} PNGs)"] if figs else []


def _g(v) -> str:
    v = _num(v)
    return "-" if v is None else f"{v:.3g}"


def _tensorboard(out: Path) -> list[str]:
    return [f"tensorboard --logdir {_shown(out / 'tb')}"] if (out / "tb").is_dir() else []


def _emit(lines: list[str]) -> None:
    print("\n".join(lines), flush=True)


def job_line(out: Path, objective: float) -> None:
    """One line per job of a sweep (the sweep's own summary comes at its end)."""
    m = _load(out / "metrics.json") or {}
    status = m.get("status", "missing")
    _emit([f"job {out.name}: status {status}, tracking MSE {_e(m.get('tracking.mse'))}, "
           f"objective {objective:.4g}"])


def train_summary(run: Path) -> None:
    """What a training run did: its run dir, the predictor's and controller's MSEs beside
    the paper's figures, where the figures are, the TensorBoard command, the tracking MSE."""
    from mobile_nn.pipeline import PAPER

    m = _load(run / "metrics.json")
    if not isinstance(m, dict):
        _emit([f"train: no metrics.json in {_shown(run)}"])
        return
    # the paper reports no closed-loop figure; its controller bound is the tracking target
    # (scripts/check_targets.py and the README use it the same way)
    target = PAPER["controller.train_mse"]
    rows = [("predictor series-parallel MSE", "predictor.series_parallel_mse"),
            ("predictor free-run MSE", "predictor.parallel_mse"),
            ("held-out free-run MSE", "predictor.validation_parallel_mse"),
            ("controller MSE (eq. 32)", "controller.train_mse")]
    members = m.get("population.per_seed")
    members = members if isinstance(members, list) and members else None
    if members:
        def value(key):
            vals = [_num(p.get(key)) for p in members]
            return statistics.median(vals) if None not in vals else None
        seeds = [p.get("seed") for p in members]
        head = f"train: population of {len(members)} (seeds {seeds[0]}-{seeds[-1]})"
        column = f"median of {len(members)}"
    else:
        value = m.get
        head = f"train: seed {m.get('seed')}"
        column = "this run"
    lines = [f"{head}, status {m.get('status')}, {_num(m.get('timing_s.total')) or 0.0:.1f} s",
             f"  {'':30s}  {column:>12s}  paper"]
    for label, key in rows:
        v, paper = _num(value(key)), PAPER.get(key)
        cmp = "(not reported)" if paper is None else f"< {paper:.1e}" + (
            "" if v is None else "  meets" if v <= paper else "  misses")
        lines.append(f"  {label:30s}  {_e(v):>12s}  {cmp}")
    if members:
        ok = [(v, p.get("seed")) for p in members
              if p.get("status") == "ok" and (v := _num(p.get("tracking.mse"))) is not None]
        failed = f" ({len(members) - len(ok)} failed)" if len(ok) < len(members) else ""
        worst = f"worst {_e(max(ok)[0])} (seed {max(ok)[1]})" if ok else "none finished"
        lines += [*_figures(run, " (member 0)"),
                  f"per member: {_shown(run / 'members')}/<i>/ (metrics.json, predictor.pt, controller.pt)",
                  *_tensorboard(run),
                  f"population: {sum(v <= target for v, _ in ok)}/{len(members)} reached tracking MSE <= "
                  f"{target:.1e}{failed}; median {_e(statistics.median(v for v, _ in ok) if ok else None)}, "
                  f"{worst} -> {_shown(run)}"]
    else:
        mse = _num(m.get("tracking.mse"))
        verdict = "" if mse is None else ", meets" if mse <= target else ", misses"
        lines += [*_figures(run), *_tensorboard(run),
                  f"tracking MSE {_e(mse)} (paper's bound {target:.1e}{verdict}) -> {_shown(run)}"]
    _emit(lines)


def evaluate_summary(out: Path) -> None:
    """What an evaluation did: controller, trajectory and scenario, its headline metrics,
    where the table (metrics.json), rollout and figures are, the tracking MSE."""
    m = _load(out / "metrics.json")
    if not isinstance(m, dict):
        _emit([f"evaluate: no metrics.json in {_shown(out)}"])
        return
    lines = [f"evaluate: {m.get('controller')} on {m.get('trajectory')}, scenario {m.get('scenario')}, "
             f"status {m.get('status')}",
             f"  position RMSE {_g(m.get('tracking.position_rmse'))} m (final period "
             f"{_g(m.get('tracking.final_period_position_rmse'))} m), heading RMSE "
             f"{_g(m.get('tracking.heading_rmse'))} rad, control effort {_g(m.get('tracking.control_effort'))}"]
    per = m.get("tracking.per_period_position_rmse") or []
    if len(per) > 1:
        lines.append("  position RMSE per period (m): " + " ".join(_g(v) for v in per[:8])
                     + (" ..." if len(per) > 8 else ""))
    lines.append(f"metrics: {_shown(out / 'metrics.json')}, rollout: {_shown(out / 'rollout.npz')}")
    lines += [*_figures(out), *_tensorboard(out)]
    lines.append(f"tracking MSE {_e(m.get('tracking.mse'))} -> {_shown(out)}")
    _emit(lines)


def compare_summary(out: Path, seconds: float, max_scenarios: int = 6) -> None:
    """What a comparison did: per scenario, the controllers by mean tracking MSE (best
    first), and where its tables and figures are."""
    rows = _load(out / "comparison.json")
    if not isinstance(rows, list):
        _emit([f"compare: no comparison.json in {_shown(out)}"])
        return
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    seeds = rows[0].get("seeds", []) if rows else []
    lines = [f"compare: {len(controllers)} controllers x {len(scenarios)} scenarios x seeds {seeds}, "
             f"{seconds:.0f} s; mean tracking MSE, best first"]
    width = max((len(s) for s in scenarios), default=0)
    for s in scenarios[:max_scenarios]:
        sel = sorted((r for r in rows if r["scenario"] == s),  # no finite MSE: last
                     key=lambda r: _num(r.get("tracking_mse_mean"), math.inf))
        lines.append(f"  {s:{width}s}  " + ", ".join(
            f"{r['controller']} {_e(r.get('tracking_mse_mean'))}" + ("" if r.get("status") == "ok" else " (diverged)")
            for r in sel))
    if len(scenarios) > max_scenarios:
        lines.append(f"  ... {len(scenarios) - max_scenarios} more scenarios in comparison.md")
    lines.append(f"tables: {_shown(out / 'comparison.md')}, {_shown(out / 'comparison.json')} "
                 f"(every run: comparison_runs.json)")
    lines += [*_figures(out), *_tensorboard(out)]
    lines.append(f"output dir: {_shown(out)}")
    _emit(lines)
