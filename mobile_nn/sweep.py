"""Sweeps (``python scripts/train.py -m ...``): a run's objective, a failed job's record and the end-of-sweep summary.

* :func:`objective_value`: what a job returns to the sweeper, ``inf`` unless status ``ok`` (a failed job ranks last).
* :func:`record_failure`: ``<job dir>/metrics.json`` for a job that raised, so every job leaves a record (``status``,
  ``error``, ``objective: Infinity``).
* :class:`SweepSummary`: a Hydra callback listing every job, best first, in the sweep dir's ``summary.json`` and
  ``summary.md``; ``hydra/callbacks=summary`` enables it (``hparams_search=optuna`` does by itself)."""
from __future__ import annotations

import json
import math
import re
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Sequence

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from .checkpoint import atomic_write_bytes, write_json
from .checks import is_real

__all__ = ["objective_value", "file_stamp", "record_failure", "collect_rows", "write_summary", "SweepSummary"]

DEFAULT_OBJECTIVE = "tracking.mse"
SUMMARY_METRICS = ("tracking.mse", "tracking.position_rmse")


def _number(v: Any) -> float | None:
    """A finite float, or None (missing, non-numeric, NaN or infinite)."""
    return float(v) if is_real(v) else None


def objective_value(metrics: dict, key: str = DEFAULT_OBJECTIVE) -> float:
    """The objective a job returns: ``metrics[key]`` if the run's status is ``ok`` and the
    value is a finite number, otherwise ``inf``."""
    v = _number(metrics.get(key)) if metrics.get("status") == "ok" else None
    return math.inf if v is None else v


def file_stamp(path: str | Path) -> tuple | None:
    """Identity of a file's current version (None if absent): two stamps differ if it was (re)written between."""
    try:
        st = Path(path).stat()
    except OSError:
        return None
    return (st.st_ino, st.st_mtime_ns, st.st_size)


def record_failure(out_dir: str | Path, status: str, message: str, since: tuple | None = None,
                   traceback: str | None = None) -> Path:
    """Write ``out_dir/metrics.json`` for a job that failed with ``status``
    (``config_error``, ``diverged`` or ``error``): added to the metrics the pipeline wrote
    during this job (its stamp differs from ``since``), else replacing a stale file."""
    path = Path(out_dir) / "metrics.json"
    rec: dict = {}
    if path.is_file() and file_stamp(path) != since:
        try:
            loaded = json.loads(path.read_text())
            rec = loaded if isinstance(loaded, dict) else {}
        except (OSError, ValueError):
            rec = {}
    if rec.get("status", "ok") == "ok":
        rec["status"] = status
    rec.update(error=message, objective=math.inf)
    if traceback:
        rec["traceback"] = traceback
    write_json(path, rec)
    return path


def _job_dirs(sweep_dir: Path) -> list[Path]:
    """Directories under the sweep dir that hold a job: a ``.hydra/`` or a ``metrics.json``
    (any depth, so a ``hydra.sweep.subdir`` with '/' works; submitit's folder is skipped)."""
    found = {p.parent for marker in ("metrics.json", ".hydra") for p in sweep_dir.rglob(marker)
             if p.parent != sweep_dir and (marker != ".hydra" or p.is_dir())
             and not any(part.startswith(".") for part in p.parent.relative_to(sweep_dir).parts)}
    # drop a directory nested inside another job's directory (e.g. something under tb/)
    jobs = [j for j in found if not any(parent in found for parent in j.parents)]
    # natural order: job 10 after job 9
    return sorted(jobs, key=lambda j: [int(t) if t.isdigit() else t
                                       for t in re.split(r"(\d+)", j.relative_to(sweep_dir).as_posix())])


def _load_yaml(path: Path) -> Any:
    try:
        return OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    except Exception:  # missing, unreadable or not YAML: the row says what it can
        return None


def _job_row(sweep_dir: Path, job: Path, objective: str, metric_keys: Sequence[str]) -> dict:
    overrides = _load_yaml(job / ".hydra" / "overrides.yaml")
    job_cfg = _load_yaml(job / ".hydra" / "config.yaml")
    if isinstance(job_cfg, dict) and isinstance(job_cfg.get("objective"), str):
        objective = job_cfg["objective"]  # the objective the job itself used
    metrics, status, error = {}, "missing", "no metrics.json (the job did not finish, or was not run)"
    if (job / "metrics.json").is_file():
        try:
            metrics = json.loads((job / "metrics.json").read_text())
            if not isinstance(metrics, dict):
                raise ValueError("not a JSON object")
            status, error = str(metrics.get("status", "unknown")), metrics.get("error")
        except (OSError, ValueError) as e:
            metrics, status, error = {}, "unreadable", f"metrics.json: {e}"
    row = {"job": job.relative_to(sweep_dir).as_posix(),
           "overrides": [str(o) for o in overrides] if isinstance(overrides, list) else [],
           "objective": _number(objective_value(metrics, objective)) if metrics else None, "status": status,
           **{k: _number(metrics.get(k)) for k in metric_keys}}
    if error is not None:
        row["error"] = str(error)
    return row


def _maximize(direction: Any) -> bool:
    if isinstance(direction, (list, tuple)) or OmegaConf.is_list(direction):
        direction = direction[0] if len(direction) else "minimize"
    return str(direction).lower().rsplit(".", 1)[-1] == "maximize"


def collect_rows(sweep_dir: str | Path, objective: str = DEFAULT_OBJECTIVE,
                 metric_keys: Sequence[str] = SUMMARY_METRICS, maximize: bool = False) -> list[dict]:
    """One row per job under ``sweep_dir``, best objective first, the ones without (failed, missing) in job order."""
    sweep_dir = Path(sweep_dir)
    rows = [_job_row(sweep_dir, j, objective, metric_keys) for j in _job_dirs(sweep_dir)]
    scored = [r for r in rows if r["objective"] is not None]  # sorted stably: ties keep job order
    return (sorted(scored, key=lambda r: -r["objective"] if maximize else r["objective"])
            + [r for r in rows if r["objective"] is None])


def _fmt(v: Any) -> str:
    return "—" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v)


def write_summary(sweep_dir: str | Path, rows: list[dict], objective: str = DEFAULT_OBJECTIVE,
                  metric_keys: Sequence[str] = SUMMARY_METRICS, maximize: bool = False) -> tuple[Path, Path]:
    """Write ``summary.json`` (the rows; non-finite numbers are ``null``, the row's
    ``status`` says why) and ``summary.md`` (a table) into ``sweep_dir``."""
    sweep_dir = Path(sweep_dir)
    sweep_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = sweep_dir / "summary.json", sweep_dir / "summary.md"
    write_json(json_path, rows)

    counts = Counter(r["status"] for r in rows)
    lines = [f"# Sweep summary: {sweep_dir}", "",
             f"- objective: `{objective}` ({'maximised' if maximize else 'minimised'}); "
             f"failed or missing jobs have no objective and are listed last",
             f"- jobs: {len(rows)} ({', '.join(f'{v} {k}' for k, v in sorted(counts.items())) or 'none'})"]
    if rows and rows[0]["objective"] is not None:
        lines.append(f"- best: `{rows[0]['job']}` with {objective} = {_fmt(rows[0]['objective'])}")
    lines += ["", "| rank | job | objective | status | " + " | ".join(metric_keys) + " | overrides |",
              "|---:|---|---:|---|" + "---:|" * len(metric_keys) + "---|"]
    for i, r in enumerate(rows, 1):
        status = r["status"] + (f": {r['error']}" if r.get("error") else "")
        cells = [str(i), f"`{r['job']}`", _fmt(r["objective"]), status,
                 *(_fmt(r.get(k)) for k in metric_keys), " ".join(r["overrides"])]
        lines.append("| " + " | ".join(c.replace("|", "\\|").replace("\n", " ") for c in cells) + " |")
    atomic_write_bytes(md_path, ("\n".join(lines) + "\n").encode())
    return json_path, md_path


class SweepSummary(Callback):
    """Hydra callback: at a multirun's end, write ``summary.json`` and ``summary.md`` (every job with its objective and
    ``metrics``, best first) into the sweep dir and print the best; Optuna's info is muted unless ``hydra.verbose``."""

    def __init__(self, metrics: Iterable[str] = SUMMARY_METRICS) -> None:
        self.metrics = tuple(metrics)
        self.sweep_dir: str | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        self.sweep_dir = str(OmegaConf.select(config, "hydra.sweep.dir"))
        if "optuna" in str(OmegaConf.select(config, "hydra.sweeper._target_")) and not config.hydra.verbose:
            import optuna  # its own (coloured) console handler; only warnings, through Hydra's logging

            optuna.logging.set_verbosity(optuna.logging.WARNING)
            optuna.logging.disable_default_handler()
            optuna.logging.enable_propagation()

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = str(OmegaConf.select(config, "hydra.sweep.dir"))
        # ${now:...} in hydra.sweep.dir is cached per config, so this is normally the dir
        # the launcher used; fall back to the one seen at the start if it is not there
        if self.sweep_dir and not Path(sweep_dir).is_dir() and Path(self.sweep_dir).is_dir():
            sweep_dir = self.sweep_dir
        objective = OmegaConf.select(config, "objective", default=DEFAULT_OBJECTIVE) or DEFAULT_OBJECTIVE
        maximize = _maximize(OmegaConf.select(config, "hydra.sweeper.direction", default="minimize"))
        rows = collect_rows(sweep_dir, objective, self.metrics, maximize=maximize)
        json_path, md_path = write_summary(sweep_dir, rows, objective, self.metrics, maximize=maximize)
        n_ok = sum(r["objective"] is not None for r in rows)
        # printed, not logged: the console summary of the sweep, after every job's own line
        lines = [f"sweep: {n_ok}/{len(rows)} jobs with an objective ({objective}, "
                 f"{'maximised' if maximize else 'minimised'})"]
        if rows and rows[0]["objective"] is not None:
            best = rows[0]
            shown = [o for o in best["overrides"] if o.lower() not in best["job"].lower()]  # e.g. trial_3's
            lines.append(f"best: {best['job']} with {objective} = {best['objective']:.6g}"
                         + (f" ({' '.join(shown)})" if shown else ""))
        lines.append(f"summary: {md_path} (rows: {json_path.name})")
        print("\n".join(lines), flush=True)
