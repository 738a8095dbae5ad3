"""What the entry points print (scripts/_console.py): a short summary at the end of every
run, and other libraries' logging kept off the console unless ``hydra.verbose`` asks for it.

The smoke run is the session's shared one (conftest saves what it printed beside it); the
forced-warning runs are evaluations of it, so no extra training runs here."""
from __future__ import annotations

import io
import json
import logging
import os
import statistics
import subprocess
import sys

import pytest

from _util import REPO, train_env
from mobile_nn.pipeline import PAPER

sys.path.insert(0, str(REPO / "scripts"))
import _console  # noqa: E402

EVAL = REPO / "scripts" / "evaluate.py"
#: summary row label -> metrics.json key, for the rows the paper has a figure for
PAPER_ROWS = {"predictor series-parallel MSE": "predictor.series_parallel_mse",
              "predictor free-run MSE": "predictor.parallel_mse",
              "controller MSE (eq. 32)": "controller.train_mse"}


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def _shown(path) -> str:
    """How the summaries print a path (relative when under the working directory)."""
    rel = os.path.relpath(path, REPO)
    return rel if not rel.startswith("..") else str(path)


def _check_plain(text: str) -> None:
    assert "\x1b[" not in text, "colour codes on the console"
    assert 3 <= len(_lines(text)) <= 12, f"summary is {len(_lines(text))} lines:\n{text}"


# ---------------------------------------------------------------- scripts/train.py experiment=smoke
@pytest.fixture(scope="module")
def smoke_console(smoke_run) -> tuple[str, str]:
    return (smoke_run.parent / "stdout.txt").read_text(), (smoke_run.parent / "stderr.txt").read_text()


def test_smoke_run_ends_with_its_run_dir_and_tracking_mse(smoke_run, smoke_metrics, smoke_console):
    out, _ = smoke_console
    _check_plain(out)
    last = _lines(out)[-1]
    assert _shown(smoke_run) in last, last
    assert "tracking MSE" in last and f"{smoke_metrics['tracking.mse']:.2e}" in last, last


def test_smoke_summary_puts_the_metrics_beside_the_papers(smoke_run, smoke_metrics, smoke_console):
    out, _ = smoke_console
    lines = [ln.strip() for ln in _lines(out)]
    for label, key in PAPER_ROWS.items():
        row = next(ln for ln in lines if ln.startswith(label))
        assert f"{smoke_metrics[key]:.2e}" in row and f"{PAPER[key]:.1e}" in row, row
        assert row.endswith("meets" if smoke_metrics[key] <= PAPER[key] else "misses"), row
    assert f"tensorboard --logdir {_shown(smoke_run / 'tb')}" in lines
    n_figs = len(list((smoke_run / "figures").glob("*.png")))
    assert f"figures: {_shown(smoke_run / 'figures')} ({n_figs} PNGs)" in lines


def test_smoke_run_console_has_no_library_logging(smoke_console):
    text = "\n".join(smoke_console).lower()
    assert "matplotlib" not in text and "font" not in text and "absl" not in text, text


# ---------------------------------------------------------------- a library warning on import, forced
@pytest.fixture(scope="module")
def forced_warning(smoke_run, tmp_path_factory):
    """scripts/evaluate.py with MPLCONFIGDIR under a file: matplotlib cannot create it, so
    it warns when the first figure imports it (to stderr, were it not for the project's
    console filter) and builds a fresh font cache in a temporary dir. (``hydra.verbose`` and
    records held from before Hydra configures logging are checked in process below.)"""
    root = tmp_path_factory.mktemp("console")
    (root / "a_file").write_text("")
    env = {**train_env(), "MPLCONFIGDIR": str(root / "a_file" / "mpl")}
    out = root / "eval"
    cmd = [sys.executable, str(EVAL), f"run={smoke_run}", "figures=true", "scenario.periods=0.2",
           "progress=false", f"hydra.run.dir={out}"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout, proc.stderr, out


def test_a_library_warning_goes_to_the_log_file_not_the_console(forced_warning):
    stdout, stderr, out = forced_warning
    log = (out / "evaluate.log").read_text()
    assert "[matplotlib][WARNING]" in log, f"matplotlib did not warn (the test's premise):\n{log}"
    assert "matplotlib" not in (stdout + stderr).lower(), stdout + stderr
    assert stderr == ""


def test_evaluate_summary(forced_warning):
    stdout, _, out = forced_warning
    _check_plain(stdout)
    m = json.loads((out / "metrics.json").read_text())
    lines = _lines(stdout)
    assert lines[0].startswith(f"evaluate: {m['controller']} on {m['trajectory']}, scenario {m['scenario']}")
    assert f"metrics: {_shown(out / 'metrics.json')}" in stdout
    assert f"tensorboard --logdir {_shown(out / 'tb')}" in lines
    assert lines[-1] == f"tracking MSE {m['tracking.mse']:.2e} -> {_shown(out)}"


# ---------------------------------------------------------------- in process
def test_population_summary_is_one_line_for_the_members(tmp_path, capsys):
    """64 members: still a dozen lines; the population line counts the members at the
    paper's bound and gives the median and the worst."""
    target = PAPER["controller.train_mse"]
    members = [{"seed": 10 + i, "status": "ok" if i != 5 else "diverged", "tracking.mse": 4e-4 * (i % 11 + 1),
                "predictor.series_parallel_mse": 1e-6 * (i + 1), "predictor.parallel_mse": 2e-5,
                "predictor.validation_parallel_mse": 3e-5, "controller.train_mse": 1e-4 * (i + 1)} for i in range(64)]
    metrics = {**members[0], "status": "diverged", "timing_s.total": 12.0, "population.per_seed": members}
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    _console.train_summary(tmp_path)
    out = capsys.readouterr().out
    _check_plain(out)
    ok = [(m["tracking.mse"], m["seed"]) for m in members if m["status"] == "ok"]
    last = _lines(out)[-1]
    assert last.startswith(f"population: {sum(v <= target for v, _ in ok)}/64 reached tracking MSE <= "
                           f"{target:.1e} (1 failed); "), last
    assert f"median {statistics.median(v for v, _ in ok):.2e}, worst {max(ok)[0]:.2e} (seed {max(ok)[1]})" in last
    assert last.endswith(f" -> {_shown(tmp_path)}")
    row = next(ln for ln in _lines(out) if ln.strip().startswith("predictor series-parallel MSE"))
    assert f"{statistics.median(m['predictor.series_parallel_mse'] for m in members):.2e}" in row


@pytest.fixture
def root_logging():
    """Give the test the root logger to configure as Hydra would, and restore it."""
    root = logging.getLogger()
    saved, level = root.handlers[:], root.level
    yield root
    root.handlers[:] = saved
    root.setLevel(level)


@pytest.mark.parametrize("verbose", [False, True])
def test_quiet_console_keeps_library_records_in_the_file_only(root_logging, tmp_path, verbose):
    _console.hold_import_logs()
    logging.getLogger("matplotlib.font_manager").warning("held on import")  # Hydra has not configured yet
    console, log = io.StringIO(), tmp_path / "run.log"
    root_logging.handlers[:] = [logging.StreamHandler(console), logging.FileHandler(log)]  # Hydra's job_logging
    root_logging.setLevel(logging.INFO)
    _console.quiet_console(verbose)
    logging.getLogger("absl").warning("a library's warning")
    logging.getLogger("mobile_nn.sweep").info("the project's own")
    logging.getLogger("tensorboard").error("a library's error")
    for h in root_logging.handlers:
        h.flush()
    shown, kept = console.getvalue(), log.read_text()
    for msg in ("held on import", "a library's warning", "the project's own", "a library's error"):
        assert msg in kept, msg  # the file keeps everything
    assert "the project's own" in shown and "a library's error" in shown
    assert ("held on import" in shown) == verbose and ("a library's warning" in shown) == verbose, shown


# ---------------------------------------------------------------- allocator settings

@pytest.mark.skipif(not (sys.platform.startswith("linux") and __import__("platform").libc_ver()[0] == "glibc"),
                    reason="the malloc settings are glibc's")
def test_entry_points_restart_once_with_the_malloc_settings():
    """The restart keeps the process id and the arguments, sets every setting, and happens
    once; a setting the user gave, or MOBILE_NN_MALLOC=default, leaves the process alone."""
    code = ("import os, sys; sys.path.insert(0, 'scripts'); import _console; "
            "print(os.getpid(), flush=True); _console.reuse_freed_memory(); "
            "print(os.getpid(), *(os.environ.get(k) for k in _console.MALLOC_ENV), sys.argv[1:])")
    env = {k: v for k, v in train_env().items() if k not in _console.MALLOC_ENV and k != "MOBILE_NN_MALLOC"}
    lines = subprocess.run([sys.executable, "-c", code, "x=1"], cwd=REPO, env=env, capture_output=True, text=True,
                           timeout=60, check=True).stdout.splitlines()
    # the first process prints its id and restarts; the second prints it again, then the settings
    assert len(lines) == 3, f"expected exactly one restart:\n{lines}"
    pid, again, (pid2, *values, args) = lines[0], lines[1], lines[2].split(" ", 1 + len(_console.MALLOC_ENV))
    assert pid == again == pid2
    assert values == list(_console.MALLOC_ENV.values()) and args == "['x=1']"
    for extra in ({"MALLOC_TOP_PAD_": "0"}, {"MOBILE_NN_MALLOC": "default"}):
        lines = subprocess.run([sys.executable, "-c", code], cwd=REPO, env={**env, **extra}, capture_output=True,
                               text=True, timeout=60, check=True).stdout.splitlines()
        assert len(lines) == 2 and lines[1].split()[1:1 + len(_console.MALLOC_ENV)] != list(_console.MALLOC_ENV.values())


def test_check_targets_says_when_it_reuses_a_finished_run(tmp_path, capsys):
    # a reused run's timings are the old run's: the script must say so, not pass them off as new
    import importlib.util

    spec = importlib.util.spec_from_file_location("check_targets", REPO / "scripts" / "check_targets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    (tmp_path / "metrics.json").write_text('{"tracking.mse": 0.001, "timing_s.total": 12.0}')
    assert mod._run("train.py", tmp_path, "seed=0")["timing_s.total"] == 12.0
    line = capsys.readouterr().out
    assert "reused" in line and str(tmp_path) in line
