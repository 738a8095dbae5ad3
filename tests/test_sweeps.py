"""Sweeps: multirun layout, TensorBoard per job, launchers, Optuna search, failed jobs and the
end-of-sweep summary (mobile_nn/sweep.py). The sweeps run ``scripts/train.py -m`` in a
subprocess on experiment=smoke."""
from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
TRAIN = REPO / "scripts" / "train.py"
SMOKE = ["experiment=smoke", "progress=false", "figures=false"]
UNSAFE = re.compile(r'[\s<>:"/\\|?*\x00-\x1f]')  # not portable in a file name


def _has(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


needs_joblib = pytest.mark.skipif(not _has("hydra_plugins.hydra_joblib_launcher"),
                                  reason="hydra-joblib-launcher not installed (pip install '.[joblib]')")
needs_submitit = pytest.mark.skipif(not _has("hydra_plugins.hydra_submitit_launcher"),
                                    reason="hydra-submitit-launcher not installed (pip install '.[submitit]')")
needs_optuna = pytest.mark.skipif(not _has("hydra_plugins.hydra_optuna_sweeper"),
                                  reason="hydra-optuna-sweeper not installed (pip install '.[optuna]')")


def _in_primary_defaults(group: str) -> bool:
    defaults = OmegaConf.to_container(OmegaConf.load(REPO / "conf" / "config.yaml")).get("defaults", [])
    return any(isinstance(d, dict) and any(k.split()[-1] == group for k in d) for d in defaults)


# `hparams_search=optuna` once conf/config.yaml lists `hparams_search: null`, else `+hparams_search=`
OPTUNA = ("" if _in_primary_defaults("hparams_search") else "+") + "hparams_search=optuna"


def sweep(sweep_dir: Path, *overrides: str, timeout: float = 180) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    cmd = [sys.executable, str(TRAIN), "-m", *overrides, f"hydra.sweep.dir={sweep_dir}"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-4000:]}"
    return proc


def job_dirs(sweep_dir: Path) -> list[Path]:
    return sorted((p for p in sweep_dir.iterdir() if p.is_dir() and not p.name.startswith(".")),
                  key=lambda p: int(p.name.split("_")[-1] if p.name.startswith("trial_") else p.name.split("_")[0]))


def metrics(job: Path) -> dict:
    return json.loads((job / "metrics.json").read_text())


def overrides(job: Path) -> list[str]:
    return OmegaConf.to_container(OmegaConf.load(job / ".hydra" / "overrides.yaml"))


def strict_json(path: Path):
    """Parse rejecting NaN/Infinity (summary.json must be plain JSON)."""
    def bad(c):
        raise ValueError(f"non-standard JSON constant {c} in {path}")
    return json.loads(path.read_text(), parse_constant=bad)


def check_summary(sweep_dir: Path, n: int) -> list[dict]:
    rows = strict_json(sweep_dir / "summary.json")
    assert isinstance(rows, list) and len(rows) == n
    names = {j.name for j in job_dirs(sweep_dir)}
    assert {r["job"] for r in rows} == names
    for r in rows:
        assert {"job", "overrides", "objective", "status", "tracking.mse", "tracking.position_rmse"} <= r.keys()
        assert r["overrides"] == overrides(sweep_dir / r["job"])
    finite = [r["objective"] for r in rows if r["objective"] is not None]
    assert finite == sorted(finite), "summary is not best-first"
    assert all(r["objective"] is not None for r in rows[:len(finite)]), "a failed job ranks above a scored one"
    md = (sweep_dir / "summary.md").read_text()
    assert all(f"`{r['job']}`" in md for r in rows)
    return rows


def hparams_by_run(sweep_dir: Path) -> dict[str, dict]:
    """What `tensorboard --logdir <sweep dir>` sees: run name -> hparams of its session."""
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer
    from tensorboard.plugins.hparams import plugin_data_pb2

    mux = EventMultiplexer()
    mux.AddRunsFromDirectory(str(sweep_dir))
    mux.Reload()
    out = {}
    for run, tags in mux.PluginRunToTagToContent("hparams").items():
        for content in tags.values():
            data = plugin_data_pb2.HParamsPluginData.FromString(content)
            if data.HasField("session_start_info"):
                hp = data.session_start_info.hparams
                out[run] = {k: (v.number_value if v.HasField("number_value") else v.string_value)
                            for k, v in hp.items()}
    return out


# ---------------------------------------------------------------- subprocess sweeps
def test_grid_sweep_job_dirs_tensorboard_and_summary(tmp_path):
    sd = tmp_path / "grid"
    proc = sweep(sd, *SMOKE, "controller.lr=0.01,0.05", "predictor.hidden=6,8", "hydra/callbacks=summary")
    jobs = job_dirs(sd)
    assert len(jobs) == 4
    grid = set()
    for i, job in enumerate(jobs):
        assert job.name.startswith(f"{i}_")
        assert not UNSAFE.search(job.name) and len(job.name.encode()) <= 255, job.name
        ov = overrides(job)
        lr = next(o for o in ov if o.startswith("controller.lr=")).split("=")[1]
        hidden = next(o for o in ov if o.startswith("predictor.hidden=")).split("=")[1]
        assert f"controller.lr={lr}" in job.name and f"predictor.hidden={hidden}" in job.name
        grid.add((float(lr), int(hidden)))
        assert metrics(job)["status"] == "ok"
        assert any((job / "tb").glob("events.out.tfevents.*")), f"no TensorBoard events in {job}/tb"
    assert grid == {(0.01, 6), (0.01, 8), (0.05, 6), (0.05, 8)}

    hp = hparams_by_run(sd)
    assert sorted(hp) == sorted(f"{j.name}/tb" for j in jobs)  # one run per job, each its own dir
    for job in jobs:
        cfg = OmegaConf.load(job / "config.yaml")
        assert hp[f"{job.name}/tb"]["controller.lr"] == pytest.approx(cfg.controller.lr)
        assert hp[f"{job.name}/tb"]["predictor.hidden"] == cfg.predictor.hidden

    rows = check_summary(sd, 4)
    for r in rows:
        m = metrics(sd / r["job"])
        assert r["status"] == "ok"
        assert r["objective"] == pytest.approx(m["tracking.mse"])
        assert r["tracking.position_rmse"] == pytest.approx(m["tracking.position_rmse"])
    # the console: one line per job, then the summary's best job and path
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert sorted(ln.split(":")[0] for ln in lines if ln.startswith("job ")) == sorted(f"job {j.name}" for j in jobs)
    assert lines[-3].startswith("sweep: 4/4 jobs with an objective")
    assert lines[-2] == f"best: {rows[0]['job']} with tracking.mse = {rows[0]['objective']:.6g}"
    assert lines[-1].startswith(f"summary: {sd / 'summary.md'}")


def test_failed_job_is_recorded_and_the_sweep_completes(tmp_path):
    sd = tmp_path / "fail"
    proc = sweep(sd, *SMOKE, "controller.lr=0.01,-1", "hydra/callbacks=summary")  # asserts exit code 0
    assert "error: controller.lr=-1" in proc.stderr
    good, bad = job_dirs(sd)
    assert metrics(good)["status"] == "ok" and math.isfinite(metrics(good)["tracking.mse"])
    m = metrics(bad)
    assert m["status"] == "config_error" and "controller.lr" in m["error"] and m["objective"] == math.inf
    assert (bad / ".hydra" / "overrides.yaml").is_file()  # the failed job's dir is kept
    rows = check_summary(sd, 2)
    assert [r["job"] for r in rows] == [good.name, bad.name]
    assert rows[0]["objective"] == pytest.approx(metrics(good)["tracking.mse"])
    assert rows[1]["status"] == "config_error" and rows[1]["objective"] is None
    assert "controller.lr" in rows[1]["error"]


@needs_joblib
def test_joblib_launcher(tmp_path):
    """Jobs running at the same time each get their own dir, config and metrics."""
    sd = tmp_path / "joblib"
    tiny = ["identification.series_parallel.epochs=1", "identification.parallel.epochs=1", "controller.epochs=1"]
    proc = sweep(sd, *SMOKE, *tiny, "seed=0,1,2,3", "hydra/launcher=joblib", "hydra/callbacks=summary")
    assert "Joblib.Parallel(n_jobs=2" in proc.stdout + proc.stderr  # the project preset's default
    assert "Warning" not in proc.stderr, proc.stderr  # not Hydra's about the preset's name (nor any other)
    jobs = job_dirs(sd)
    assert len(jobs) == 4 and all(metrics(j)["status"] == "ok" for j in jobs)
    for j in jobs:
        seed = metrics(j)["seed"]
        assert f"seed={seed}" in overrides(j), (j.name, seed)
        assert OmegaConf.load(j / "config.yaml").seed == seed
    assert sorted(metrics(j)["seed"] for j in jobs) == [0, 1, 2, 3]
    assert len({metrics(j)["tracking.mse"] for j in jobs}) == 4  # four different runs, none overwritten
    hydra_cfg = OmegaConf.load(jobs[0] / ".hydra" / "hydra.yaml").hydra
    assert hydra_cfg.launcher._target_.endswith("JoblibLauncher") and hydra_cfg.launcher.n_jobs == 2
    check_summary(sd, 4)


@needs_submitit
def test_submitit_local_launcher(tmp_path):
    sd = tmp_path / "submitit"
    sweep(sd, *SMOKE, "controller.lr=0.01,0.05", "hydra/launcher=submitit_local", "hydra/callbacks=summary")
    jobs = job_dirs(sd)
    assert len(jobs) == 2 and all(metrics(j)["status"] == "ok" for j in jobs)
    assert len([p for p in (sd / ".submitit").glob("*/*_result.pkl")]) == 2  # ran as submitit jobs
    check_summary(sd, 2)


@needs_optuna
def test_optuna_search(tmp_path):
    sd = tmp_path / "optuna"
    proc = sweep(sd, *SMOKE, OPTUNA, "hydra.sweeper.n_trials=2")  # the preset enables the summary itself
    assert "\x1b[" not in proc.stdout + proc.stderr  # Optuna's coloured console handler is off
    assert proc.stdout.splitlines()[-2].startswith("best: trial_")
    jobs = job_dirs(sd)
    assert [j.name for j in jobs] == ["trial_0", "trial_1"]
    params = OmegaConf.load(REPO / "conf" / "hparams_search" / "optuna.yaml").hydra.sweeper.params
    objectives = []
    for job in jobs:
        cfg = OmegaConf.load(job / "config.yaml")
        swept = {o.split("=")[0] for o in overrides(job)}
        assert set(params) <= swept
        assert 1e-4 <= cfg.controller.smoothness_weight <= 0.03 and 1 <= cfg.controller.horizon <= 8
        assert 4 <= cfg.predictor.hidden <= 12
        assert 6 <= cfg.controller.model.hidden <= 16 and 0.3 <= cfg.predictor.alpha_range[1] <= 1.0
        m = metrics(job)
        assert m["status"] == "ok"
        objectives.append(m["tracking.mse"])
    result = OmegaConf.load(sd / "optimization_results.yaml")
    assert result.best_value == pytest.approx(min(objectives))
    rows = check_summary(sd, 2)
    assert rows[0]["objective"] == pytest.approx(result.best_value)


# ---------------------------------------------------------------- in-process pieces
@pytest.mark.parametrize("exc, status", [
    ("config", "config_error"), ("diverged", "diverged"), ("checkpoint", "error"), ("bug", "error")])
def test_report_errors_records_failed_multirun_job(tmp_path, exc, status):
    from mobile_nn.app import report_errors
    from mobile_nn.errors import CheckpointError, ConfigError, Diverged

    errors = {"config": ConfigError("controller.lr=-1: must be positive"),
              "diverged": Diverged("controller", 3, "non-finite loss nan"),
              "checkpoint": CheckpointError("checkpoint not found: x.pt"),
              "bug": ZeroDivisionError("division by zero")}
    (tmp_path / ".hydra").mkdir()
    (tmp_path / "metrics.json").write_text('{"status": "ok", "tracking.mse": 0.1}')  # stale, earlier run

    def fail():
        raise errors[exc]

    assert report_errors(fail, tmp_path, multirun=True) == math.inf
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["status"] == status and m["objective"] == math.inf and str(errors[exc]) in m["error"]
    assert "tracking.mse" not in m  # the stale record was replaced
    assert ("traceback" in m) == (exc == "bug")
    assert (tmp_path / ".hydra").is_dir()


def test_report_errors_single_run_unchanged(tmp_path):
    from mobile_nn.app import report_errors
    from mobile_nn.errors import ConfigError

    def bug():
        raise ZeroDivisionError("x")

    def bad_config():
        raise ConfigError("seed=-1: must be a non-negative integer")

    with pytest.raises(ZeroDivisionError):
        report_errors(bug, tmp_path / "a")
    with pytest.raises(SystemExit) as e:
        report_errors(bad_config, tmp_path / "b")
    assert e.value.code == 2
    assert not (tmp_path / "a" / "metrics.json").exists() and not (tmp_path / "b" / "metrics.json").exists()


def test_failure_keeps_metrics_the_pipeline_wrote(tmp_path):
    from mobile_nn.app import report_errors

    def late_failure():
        (tmp_path / "metrics.json").write_text('{"status": "ok", "tracking.mse": 0.25}')
        raise RuntimeError("after the metrics")

    assert report_errors(late_failure, tmp_path, multirun=True) == math.inf
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["tracking.mse"] == 0.25 and m["status"] == "error" and "after the metrics" in m["error"]


def test_objective_value():
    from mobile_nn.sweep import objective_value

    assert objective_value({"status": "ok", "tracking.mse": 0.5}) == 0.5
    assert objective_value({"status": "ok", "tracking.mse": float("nan")}) == math.inf
    assert objective_value({"status": "diverged", "tracking.mse": 0.5}) == math.inf
    assert objective_value({"status": "ok"}, "tracking.mess") == math.inf
    assert objective_value({"status": "ok", "x": 2}, "x") == 2.0


def _fake_job(sweep_dir: Path, name: str, over: list[str], metrics_text: str | None) -> None:
    job = sweep_dir / name
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(over)))
    if metrics_text is not None:
        (job / "metrics.json").write_text(metrics_text)


@pytest.mark.parametrize("direction", ["minimize", "maximize"])
def test_summary_is_robust_to_incomplete_jobs(tmp_path, direction):
    from mobile_nn.sweep import SweepSummary

    _fake_job(tmp_path, "0_a=1", ["a=1"], '{"status": "ok", "tracking.mse": 0.3, "tracking.position_rmse": 0.2}')
    _fake_job(tmp_path, "1_a=2", ["a=2"], None)  # killed before it wrote anything
    _fake_job(tmp_path, "2_a=3", ["a=3"], '{"status": "ok", "tr')  # truncated
    _fake_job(tmp_path, "3_a=4", ["a=4"], '{"status": "diverged", "tracking.mse": NaN}')
    _fake_job(tmp_path, "10_a=5", ["a=5"], '{"status": "ok", "tracking.mse": 0.1, "tracking.position_rmse": Infinity}')
    (tmp_path / ".submitit" / "1").mkdir(parents=True)
    (tmp_path / ".submitit" / "1" / "metrics.json").write_text("{}")  # not a job
    cfg = OmegaConf.create({"objective": "tracking.mse",
                            "hydra": {"sweep": {"dir": str(tmp_path)}, "sweeper": {"direction": direction}}})
    cb = SweepSummary()
    cb.on_multirun_start(config=cfg)
    cb.on_multirun_end(config=cfg)
    rows = strict_json(tmp_path / "summary.json")
    scored = ["10_a=5", "0_a=1"] if direction == "minimize" else ["0_a=1", "10_a=5"]
    assert [r["job"] for r in rows] == scored + ["1_a=2", "2_a=3", "3_a=4"]
    by_job = {r["job"]: r for r in rows}
    assert by_job["1_a=2"]["status"] == "missing" and by_job["1_a=2"]["objective"] is None
    assert by_job["2_a=3"]["status"] == "unreadable"
    assert by_job["3_a=4"]["status"] == "diverged" and by_job["3_a=4"]["tracking.mse"] is None
    assert by_job["10_a=5"]["tracking.position_rmse"] is None and by_job["10_a=5"]["overrides"] == ["a=5"]
    assert "missing" in (tmp_path / "summary.md").read_text()
