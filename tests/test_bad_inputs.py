"""A table of bad command-line inputs for scripts/train.py and scripts/evaluate.py.

Every row must fail *before any work starts* with ONE line that names the full config key
(the substring in the table), a non-zero exit, and no traceback. Most rows are checked in
process (the same precheck -> compose -> validate/build path the scripts take, which is
fast); the rows marked ``CLI`` also run the real script in a subprocess and check the exit
code, that stderr is exactly one non-empty line, that no traceback is printed and that
no output (metrics.json, checkpoints) is written.
"""
from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from _util import train_env
from mobile_nn.app import check_group_overrides, evaluate_main, precheck, train_main
from mobile_nn.errors import CheckpointError, ConfigError

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
SCRIPTS = {"train": REPO / "scripts" / "train.py", "evaluate": REPO / "scripts" / "evaluate.py"}
CONFIG_NAME = {"train": "config", "evaluate": "evaluate"}
NOWHERE = "/nonexistent/mobile-nn/run"
CLI = True

# (script, overrides, substring the one-line message must contain, also run the CLI?)
# train rows run with experiment=smoke; evaluate rows with run=<the smoke run>.
ROWS = [
    # unknown group options and keys (caught by app.precheck before Hydra starts)
    ("train", "predictor=foo", "predictor", CLI),
    ("train", "trajectory=foo", "trajectory", False),
    ("train", "foo=1", "foo", CLI),
    ("train", "controller.foo=1", "controller.foo", False),
    # unknown options of Hydra's own groups (its plugins' options count as known)
    ("train", "hydra/launcher=nope", "hydra/launcher", CLI),
    ("train", "hydra/sweeper=nope", "hydra/sweeper", False),
    ("train", "hydra/callbacks=nope", "hydra/callbacks", False),
    ("train", "-m hydra/callbacks=nope", "hydra/callbacks", CLI),  # a sweep too
    ("train", "hydra/sweeper/sampler=nope", "hydra/sweeper/sampler", False),
    ("train", "hydra/nope=basic", "hydra/nope", False),
    ("evaluate", "hydra/launcher=nope", "hydra/launcher", False),
    # non-positive / wrong-typed / non-finite numbers
    ("train", "robot.Ts=0", "robot.Ts", CLI),
    ("train", "robot.Ts=-0.1", "robot.Ts", False),
    ("train", "robot.L=0", "robot.L", False),
    ("train", "robot.L=-0.3", "robot.L", False),
    ("train", "robot.Ts=abc", "robot.Ts", False),
    ("train", "robot.L=inf", "robot.L", False),
    ("train", "identification.series_parallel.epochs=-1", "identification.series_parallel.epochs", False),
    ("train", "controller.epochs=-5", "controller.epochs", False),
    ("train", "controller.restarts=0", "controller.restarts", False),
    ("train", "controller.restart_epochs=1.5", "controller.restart_epochs", False),
    ("train", "controller.epochs=2.5", "controller.epochs", False),
    ("train", "controller.epochs=abc", "controller.epochs", False),
    ("train", "identification.parallel.lr=0", "identification.parallel.lr", False),
    ("train", "identification.parallel.lr=-1", "identification.parallel.lr", False),
    ("train", "identification.parallel.error_units=metres", "identification.parallel.error_units", False),
    ("train", "+controller.error_units=physical", "controller.error_units", False),
    ("train", "identification.parallel.patience=0", "identification.parallel.patience", False),
    ("train", "+controller.patience=5", "controller.patience", False),
    ("train", "controller.lr=0", "controller.lr", False),
    ("train", "controller.lr=-1", "controller.lr", False),
    ("train", "controller.lr=nan", "controller.lr", False),
    ("train", "identification.series_parallel.lr=inf", "identification.series_parallel.lr", False),
    ("train", "controller.lr_final=0", "controller.lr_final", False),
    ("train", "controller.lr_final=abc", "controller.lr_final", False),
    ("train", "controller.updates_per_epoch=0", "controller.updates_per_epoch", False),
    ("train", "controller.keep_best=maybe", "controller.keep_best", False),
    ("train", "predictor.hidden=0", "predictor.hidden", CLI),
    ("train", "predictor.hidden=1e30", "predictor.hidden", False),
    ("train", "controller.model.hidden=0", "controller.model.hidden", False),
    ("train", "controller.model.hidden=abc", "controller.model.hidden", False),
    ("train", "excitation.n_patterns=abc", "excitation.n_patterns", False),
    ("train", "excitation.n_sequences=0", "excitation.n_sequences", False),
    ("train", "excitation.small_amplitude=-0.05", "excitation.small_amplitude", False),
    ("train", "excitation.batch=0", "excitation.batch", False),
    ("train", "predictor.init_scale=nan", "predictor.init_scale", False),
    ("train", "controller.model.init_scale=abc", "controller.model.init_scale", False),
    ("train", "controller.train_periods=0", "controller.train_periods", False),
    ("train", "controller.train_robots=0", "controller.train_robots", False),
    ("train", "controller.horizon=0", "controller.horizon", False),
    ("train", "seed=-1", "seed", False),
    ("train", "seed=abc", "seed", False),
    ("train", "threads=0", "threads", False),
    ("train", "validation_sequences=0", "validation_sequences", False),
    ("train", "checkpoint.every=-1", "checkpoint.every", False),
    ("train", "checkpoint.every=abc", "checkpoint.every", False),
    ("train", "debug.kill_after=foo", "debug.kill_after", False),
    ("train", "figures=maybe", "figures", False),
    ("train", "dtype=float16", "dtype", False),
    # negative noise, lists of the wrong length
    ("train", "controller.start_noise=[-0.1,0.1,0.3]", "controller.start_noise", False),
    ("train", "controller.start_noise=[0.1,0.1]", "controller.start_noise", False),
    ("train", "excitation.q0=[0.75,-0.1]", "excitation.q0", False),
    ("train", "excitation.level_range=[0.5]", "excitation.level_range", False),
    ("train", "trajectory.q0=[0,0]", "trajectory.q0", False),
    ("train", "trajectory.centre=abc", "trajectory.centre", False),
    # invalid enums
    ("train", "identification.series_parallel.optimizer=foo", "identification.series_parallel.optimizer", CLI),
    ("train", "controller.optimizer=foo", "controller.optimizer", False),
    # optimisers that do not fit the stage (app.stage_config)
    ("train", "identification.parallel.optimizer._target_=torch.optim.LBFGS population=2",
     "identification.parallel.optimizer", CLI),  # one line search for all members would couple them
    # least squares needs a loss with residuals: eq. 42/48's literal surrogate has none
    ("train", "controller.frame=literal", "controller.optimizer", CLI),
    ("train", "controller.v_max=0", "controller.v_max", False),
    ("train", "controller.v_max=nan", "controller.v_max", False),
    ("train", "controller.v_max=-1.5", "controller.v_max", False),
    ("train", "controller.model.feedforward=yes", "controller.model.feedforward", False),
    ("train", "controller.model.bound_knee=1", "controller.model.bound_knee", False),
    ("train", "controller.model.bound_knee=-0.1", "controller.model.bound_knee", False),
    ("train", "controller.model.feedforward=true controller.model.inputs=paper", "controller.model.feedforward", False),
    ("train", "controller.model.feedforward=true controller.model.L=0", "controller.model.L", False),
    ("train", "controller.smoothness_weight=-0.1", "controller.smoothness_weight", False),
    ("train", "controller.smoothness_weight=inf", "controller.smoothness_weight", False),
    ("train", "controller.q0_weight=0", "controller.q0_weight", False),
    ("train", "controller.q0_weight=nan", "controller.q0_weight", False),
    ("train", "controller.select=smooth", "controller.select", False),
    # the per-pattern recipe steps one robot-step at a time: no lookahead, no weighted start
    ("train", "controller.mode=per_pattern controller/optimizer=sgd", "controller.horizon", False),
    ("train", "controller.mode=per_pattern controller/optimizer=sgd controller.horizon=1 controller.q0_weight=2",
     "controller.q0_weight", False),
    ("train", "identification.series_parallel.mode=per_pattern", "identification.series_parallel.optimizer",
     CLI),  # the default Levenberg-Marquardt takes whole-batch steps
    ("train", "controller.mode=foo", "controller.mode", False),
    ("train", "identification.parallel.mode=foo", "identification.parallel.mode", False),
    ("train", "identification.parallel.schedule=foo", "identification.parallel.schedule", False),
    ("train", "controller.schedule=foo", "controller.schedule", False),
    ("train", "predictor.target=foo", "predictor.target", False),
    ("train", "predictor.features=foo", "predictor.features", False),
    ("train", "predictor.features=[1,2]", "predictor.features", False),
    ("train", "predictor.activation=foo", "predictor.activation", CLI),
    ("train", "controller.model.activation=foo", "controller.model.activation", False),
    ("train", "controller.frame=foo", "controller.frame", False),
    ("train", "controller.jacobian=foo", "controller.jacobian", False),
    ("train", "controller.model.inputs=foo", "controller.model.inputs", False),
    ("train", "controller.adapt_optimizer=foo", "controller.adapt_optimizer", False),
    ("train", "controller.kind=foo", "controller.kind", False),
    ("train", "trajectory.difference=foo", "trajectory.difference", False),
    # ranges and relations between values
    ("train", "excitation.level_range=[1.4,-0.4]", "excitation.level_range", CLI),
    ("train", "excitation.hold=[0,3]", "excitation.hold", False),
    ("train", "excitation.hold=[5,3]", "excitation.hold", False),
    ("train", "excitation.box=[[0,0,0],[1,1,1]]", "excitation.box", False),  # does not contain q0
    ("train", "predictor.alpha_range=[0,1.5]", "predictor.alpha_range", False),
    ("train", "predictor.beta_range=[-0.1,0.5]", "predictor.beta_range", False),
    ("train", "predictor.context_gain_max=-1", "predictor.context_gain_max", False),
    ("train", "trajectory.period=0", "trajectory.period", False),
    ("train", "trajectory.period=inf", "trajectory.period", False),
    ("train", "trajectory.amplitude_x=abc", "trajectory.amplitude_x", False),
    ("train", "trajectory=circle trajectory.radius=0", "trajectory.radius", False),
    ("train", "trajectory=circle trajectory.direction=2", "trajectory.direction", False),
    ("train", "trajectory=rounded_square trajectory.corner_radius=5", "trajectory.corner_radius", False),
    ("train", "trajectory=mixed trajectory.kinds=[circle,foo]", "trajectory.kinds", False),
    ("train", "trajectory=mixed trajectory.period_range=[20,8]", "trajectory.period_range", False),
    # a run to resume that does not exist
    ("train", f"resume={NOWHERE}", "resume", CLI),
    # evaluate.py: scenario knobs, trajectory, robot, controller, the run dir
    ("evaluate", f"run={NOWHERE}", "run=", CLI),
    ("evaluate", "scenario=foo", "scenario", False),
    ("evaluate", "foo=1", "foo", False),
    ("evaluate", "scenario.noise_std=[-0.01,0,0]", "scenario.noise_std", CLI),
    ("evaluate", "scenario.noise_std=[0.01,0.01]", "scenario.noise_std", False),
    ("evaluate", "scenario.q0_offset=abc", "scenario.q0_offset", False),
    ("evaluate", "scenario.periods=0", "scenario.periods", False),
    ("evaluate", "scenario.v_max=0", "scenario.v_max", False),
    ("evaluate", "scenario.v_max=nan", "scenario.v_max", False),
    ("evaluate", "scenario.disturbance.kind=foo", "scenario.disturbance.kind", False),
    ("evaluate", "scenario.disturbance.time=nan", "scenario.disturbance.time", False),
    ("evaluate", "scenario.disturbance.std=[0.1]", "scenario.disturbance.std", False),
    ("evaluate", "scenario.disturbance.value=0.1", "scenario.disturbance.value", False),
    ("evaluate", "scenario.mismatch.L=-1", "scenario.mismatch.L", False),
    ("evaluate", "scenario.mismatch.right_wheel=abc", "scenario.mismatch.right_wheel", False),
    ("evaluate", "scenario.dynamics.kind=foo", "scenario.dynamics.kind", False),
    ("evaluate", "scenario.dynamics.mass=0", "scenario.dynamics.mass", False),
    ("evaluate", "scenario.dynamics.kd_v=-1", "scenario.dynamics.kd_v", False),
    ("evaluate", "scenario.dynamics.substeps=abc", "scenario.dynamics.substeps", False),
    ("evaluate", "trajectory=nope", "trajectory", False),
    ("evaluate", "scenario.knob=1", "scenario.knob", False),
    ("evaluate", "scenario.seed=-1", "scenario.seed", False),
    ("evaluate", "trajectory.period=0", "trajectory.period", False),
    ("evaluate", "trajectory.centre=nan", "trajectory.centre", False),
    ("evaluate", "trajectory=mixed", "trajectory=mixed", False),
    ("evaluate", "robot.Ts=inf", "robot.Ts", False),
    ("evaluate", "controller.adapt_lr=-1", "controller.adapt_lr", False),
    ("evaluate", "controller.adapt_error=foo", "controller.adapt_error", False),
    ("evaluate", "controller.adapt_delay=-1", "controller.adapt_delay", False),
    ("train", "controller.adapt_delay=1.5", "controller.adapt_delay", False),
    ("evaluate", "dtype=float16", "dtype", False),
]
IDS = [f"{s}:{o}" for s, o, _, _ in ROWS]
CLI_ROWS = [r for r in ROWS if r[3]]


def test_the_table_is_big_enough():
    assert len(ROWS) >= 30
    assert len({(s, o) for s, o, _, _ in ROWS}) == len(ROWS), "duplicate rows"
    assert sum(1 for r in CLI_ROWS if r[0] == "train") >= 8
    assert any(r[0] == "evaluate" for r in CLI_ROWS)


def _argv(script: str, override: str, smoke_run: Path) -> list[str]:
    base = ["experiment=smoke"] if script == "train" else [f"run={smoke_run}"]
    if script == "evaluate" and override.startswith("run="):
        base = []
    return [*base, *override.split(" "), "progress=false"]


def _one_line(msg: str) -> str:
    assert msg.strip(), "empty error message"
    assert "\n" not in msg.strip(), f"message spans several lines:\n{msg}"
    return msg


def test_options_of_hydra_groups_that_exist_pass():
    check_group_overrides(["hydra/launcher=basic", "hydra/launcher=joblib", "hydra/sweeper=basic",
                           "hydra/callbacks=summary", "hydra/callbacks=null", "hydra/job_logging=disabled"])


# ---------------------------------------------------------------- in process (every row)
@pytest.mark.parametrize("script, override, key, cli", ROWS, ids=IDS)
def test_bad_input_in_process(script, override, key, cli, smoke_run, tmp_path):
    """The scripts' own path: precheck (group options, unknown keys, override syntax),
    compose, then train_main / evaluate_main, which validate everything before writing.
    (precheck composes too; it is only called when composing fails, to keep this fast.)"""
    argv = _argv(script, override, smoke_run)
    out = tmp_path / "out"
    out.mkdir()
    expected = (ConfigError, CheckpointError) if override.startswith("run=") else ConfigError
    with pytest.raises(expected) as ei:
        check_group_overrides(argv)
        try:
            with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
                cfg = compose(CONFIG_NAME[script], overrides=argv)
        except Exception:
            # what the script does: precheck composes the same way and reports in one line
            precheck(CONFIG_NAME[script], argv)
            raise AssertionError("compose failed but precheck accepted the overrides") from None
        (train_main if script == "train" else evaluate_main)(cfg, out)
    msg = _one_line(str(ei.value))
    assert key in msg, f"message does not name {key!r}: {msg}"
    # nothing was written: the failure came before any work
    left = sorted(p.name for p in out.rglob("*")) if out.exists() else []
    assert left == [], f"{script} wrote {left} before failing"


# ---------------------------------------------------------------- through the CLI (a subset)
@pytest.fixture(scope="module")
def cli_results(smoke_run, tmp_path_factory):
    """Run every CLI row once, two at a time (each is a Python start-up, ~3 s)."""
    root = tmp_path_factory.mktemp("bad_cli")

    def one(i_row):
        i, (script, override, key, _) = i_row
        run_dir = root / f"row{i}"
        env = train_env()
        if script == "full_error":  # the same bad value with HYDRA_FULL_ERROR=1
            script, env["HYDRA_FULL_ERROR"] = "train", "1"
        cmd = [sys.executable, str(SCRIPTS[script]), *_argv(script, override, smoke_run),
               f"hydra.run.dir={run_dir}"]
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
        return (i_row[1][0], override), (proc, run_dir)

    rows = CLI_ROWS + [("full_error", "robot.Ts=0", "robot.Ts", True)]
    with ThreadPoolExecutor(max_workers=2) as ex:
        return dict(ex.map(one, enumerate(rows)))


@pytest.mark.parametrize("script, override, key, cli", CLI_ROWS, ids=[f"{s}:{o}" for s, o, _, _ in CLI_ROWS])
def test_bad_input_on_the_command_line(script, override, key, cli, cli_results):
    proc, run_dir = cli_results[(script, override)]
    assert proc.returncode != 0, f"exit 0 for {override}"
    want = 3 if script == "evaluate" and override.startswith("run=") else 2  # 2: config error, 3: checkpoint
    assert proc.returncode == want, f"exit {proc.returncode}, not {want}\n{proc.stderr}"
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"stderr is not one line:\n{proc.stderr}"
    assert lines[0].startswith("error: ") and key in lines[0], lines[0]
    assert "Traceback" not in proc.stderr + proc.stdout
    if run_dir.exists():  # only what Hydra writes itself may remain (CheckpointError keeps it)
        names = {p.name for p in run_dir.iterdir()}
        assert names <= {".hydra", "train.log", "evaluate.log"}, names
        assert proc.returncode == 3, f"a config error left its run dir behind: {names}"
    assert not (run_dir / "metrics.json").exists()


def test_an_excitation_the_box_cannot_hold_ends_in_one_line(tmp_path):
    """Levels too fast for the box are found only while the data are drawn: a one-line error naming the key,
    exit 2, and the run dir records the failure (no models, no rollout)."""
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(SCRIPTS["train"]), "experiment=smoke", "excitation.level_range=[1.5,3.0]",
           "excitation.max_trials=40000", f"hydra.run.dir={run_dir}"]
    proc = subprocess.run(cmd, cwd=REPO, env=train_env(), capture_output=True, text=True, timeout=180)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: excitation:") and "excitation.box" in lines[0], lines[0]
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["status"] == "error" and "excitation.box" in m["error"]
    assert not list(run_dir.glob("*.pt")) and not (run_dir / "rollout.npz").exists()


def test_hydra_full_error_shows_the_traceback(cli_results):
    """HYDRA_FULL_ERROR=1 is the documented way to get the traceback back."""
    proc, _ = cli_results[("full_error", "robot.Ts=0")]
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr and "ConfigError" in proc.stderr and "robot.Ts" in proc.stderr
