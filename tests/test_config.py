"""Hydra configs: every group option composes, validates and builds; bad input fails cleanly."""
import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from _util import SMOKE_RUN_OVERRIDES
from mobile_nn.app import build_parts, run_config, stage_config, validate
from mobile_nn.config import ControllerTraining, RunConfig
from mobile_nn.errors import ConfigError
from mobile_nn.lm import LevenbergMarquardt
from mobile_nn.optim import StageConfig

CONF = Path(__file__).resolve().parents[1] / "conf"
GROUPS = ("robot", "excitation", "predictor", "identification", "controller", "trajectory", "experiment")


def _train_groups():
    """Config groups of the training config: the group entries of conf/config.yaml's defaults."""
    from omegaconf import OmegaConf

    groups = []
    for entry in OmegaConf.to_container(OmegaConf.load(CONF / "config.yaml"))["defaults"]:
        if isinstance(entry, dict):
            groups += [k.split(" ")[-1].split("@")[0].lstrip("/") for k in entry]
    return [g for g in groups if not g.startswith(("hydra", "override"))]


def _options():
    out = []
    for g in _train_groups():
        for f in sorted((CONF / g).glob("*.yaml")):
            out.append((g, f.stem))
    return out


OPTIONS = _options()


def _compose(*overrides, hydra_cfg=False):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=hydra_cfg)


def test_every_group_has_options():
    assert set(GROUPS) <= set(_train_groups()), _train_groups()
    groups = {g for g, _ in OPTIONS}
    assert set(GROUPS) <= groups, groups
    assert ("experiment", "smoke") in OPTIONS and ("experiment", "paper") in OPTIONS


@pytest.mark.parametrize("group, option", OPTIONS, ids=[f"{g}={o}" for g, o in OPTIONS])
def test_every_option_composes_validates_and_builds(group, option):
    from mobile_nn.robot import Unicycle
    from mobile_nn.signals import HybridPRBS
    from mobile_nn.trajectories import Trajectory

    assert _compose(f"{group}={option}", hydra_cfg=True).hydra.runtime.choices[group] == option
    cfg = _compose(f"{group}={option}")
    if group == "controller" and cfg.controller.get("kind", "neural") != "neural":
        # classical controllers need no training: train.py refuses them in one line
        with pytest.raises(ConfigError, match="evaluate.py"):
            validate(cfg)
        return
    validate(cfg)
    parts = build_parts(cfg)
    assert isinstance(parts.robot, Unicycle)
    assert isinstance(parts.excitation, HybridPRBS)
    assert isinstance(parts.trajectory, Trajectory)
    assert callable(parts.make_predictor) and callable(parts.make_controller)


def test_default_composition():
    cfg = _compose(hydra_cfg=True)
    choices = cfg.hydra.runtime.choices
    assert choices["predictor"] == "elman"
    assert choices["trajectory"] == "lemniscate"
    assert choices["experiment"] is None
    assert cfg.predictor._target_.endswith("ModifiedElman")
    assert cfg.trajectory._target_.endswith("Lemniscate")
    assert cfg.seed == 0 and cfg.dtype == "float32"


def test_smooth_experiment_is_lookahead_with_its_own_weight():
    look, smooth, default = _compose("experiment=lookahead"), _compose("experiment=smooth"), _compose()
    for key in ("horizon", "epochs"):
        assert smooth.controller[key] == look.controller[key] != default.controller[key]
    assert smooth.dtype == look.dtype == "float64"
    assert smooth.controller.smoothness_weight > look.controller.smoothness_weight
    validate(smooth)


def test_any_trajectory_experiment_is_lookahead_with_the_chord_feedforward():
    """experiment=any_trajectory trains on the lemniscate, as the default does, with the
    feedforward output and lookahead's horizon; the model node gets the robot's L and Ts."""
    anyt, look = _compose("experiment=any_trajectory", "robot.L=0.4"), _compose("experiment=lookahead")
    default = _compose()
    assert anyt.controller.model.feedforward is True
    assert default.controller.model.feedforward is False and look.controller.model.feedforward is False
    assert anyt.trajectory == default.trajectory
    assert (anyt.controller.model.L, anyt.controller.model.Ts) == (0.4, default.robot.Ts)
    assert anyt.controller.horizon == look.controller.horizon != default.controller.horizon
    assert anyt.controller.epochs < look.controller.epochs
    assert anyt.controller.train_robots == 2 * default.controller.train_robots
    assert anyt.dtype == look.dtype == "float64"
    # the start from q(0) weighs more, and keep-best scores the smoothness too; the default keeps the paper's choice
    assert anyt.controller.q0_weight > default.controller.q0_weight == 1
    assert (anyt.controller.select, default.controller.select) == ("objective", "mse")
    validate(anyt)


def test_any_trajectory_excitation_covers_the_start_transient():
    """The preset's excitation spans the wheel speeds a tracker commands when it catches up from q(0) (Kanayama's
    first command there: 2.3 m/s on the outer wheel), which the default's [-0.4, 1.4] m/s does not: a predictor
    identified on it would extrapolate exactly where the lemniscate's tracking error is made."""
    import torch

    from mobile_nn.baselines import Kanayama, _lemniscate_setup, _run

    anyt, default = _compose("experiment=any_trajectory"), _compose()
    ep, _ = _run(Kanayama(), *_lemniscate_setup())
    u = torch.as_tensor(ep.u)
    lo, hi = anyt.excitation.level_range
    assert lo <= float(u.min()) and float(u.max()) <= hi
    assert float(u.max()) > default.excitation.level_range[1]
    d_lo, d_hi = default.excitation.level_range
    assert lo <= d_lo and d_hi <= hi


def test_paper_experiment():
    cfg = _compose("experiment=paper")
    sp, par = cfg.identification.series_parallel, cfg.identification.parallel
    assert sp.epochs == 1900 and par.epochs == 3357
    assert sp.lr == pytest.approx(0.1) and par.lr == pytest.approx(0.1)
    for node in (sp.optimizer, par.optimizer, cfg.controller.optimizer):
        assert node._target_ == "torch.optim.SGD" and node._partial_ is True
    assert sp.mode == par.mode == "per_pattern"
    assert cfg.controller.epochs == 5329
    assert cfg.controller.train_robots == 1
    assert cfg.controller.lr == pytest.approx(0.1)
    assert cfg.excitation.n_sequences == 1
    assert cfg.predictor.context_gain_max is None
    validate(cfg)
    rc = run_config(cfg)
    for stage in (rc.series_parallel, rc.parallel, rc.controller.stage):
        opt = stage.optimizer([torch.zeros(1, requires_grad=True)], lr=stage.lr)
        assert type(opt) is torch.optim.SGD and opt.param_groups[0]["lr"] == pytest.approx(0.1)


def test_run_config_is_the_typed_settings():
    cfg = _compose("experiment=smoke", "seed=4", "population=3", "dtype=float32", "controller.horizon=2")
    validate(cfg)
    rc = run_config(cfg)
    assert isinstance(rc, RunConfig) and isinstance(rc.controller, ControllerTraining)
    assert rc.seed == 4 and rc.population == 3 and rc.seeds == [4, 5, 6]
    assert rc.torch_dtype == torch.float32
    assert rc.controller.horizon == 2 and rc.controller.jacobian == "predictor"
    assert rc.controller.train_robots == cfg.controller.train_robots
    assert rc.controller.start_noise == tuple(cfg.controller.start_noise)
    sp = rc.series_parallel
    assert isinstance(sp, StageConfig) and sp.epochs == cfg.identification.series_parallel.epochs
    assert sp.updates_per_epoch == cfg.identification.series_parallel.updates_per_epoch
    assert rc.parallel.epochs == cfg.identification.parallel.epochs and rc.controller.stage.epochs == cfg.controller.epochs
    assert rc.hparams["seed"] == 4 and rc.hparams["predictor.hidden"] == cfg.predictor.hidden


def test_stage_config_builds_the_optimizer_node():
    cfg = _compose("experiment=smoke")
    sp = stage_config(cfg, "identification.series_parallel")
    opt = sp.optimizer([torch.zeros(2, requires_grad=True)], lr=sp.lr)
    assert isinstance(opt, LevenbergMarquardt) and opt.damping == cfg.identification.series_parallel.optimizer.damping
    assert isinstance(stage_config(cfg, "identification.parallel").optimizer([torch.zeros(1, requires_grad=True)],
                                                                           lr=0.1), torch.optim.Adam)
    cfg = _compose("experiment=smoke", "controller/optimizer=sgd", "+controller.optimizer.momentum=0.5")
    opt = stage_config(cfg, "controller").optimizer([torch.zeros(1, requires_grad=True)], lr=0.1)
    assert type(opt) is torch.optim.SGD and opt.param_groups[0]["momentum"] == 0.5
    for bad, why in (("controller.optimizer=foo", "must be a node with _target_"),
                     ("controller.optimizer._target_=torch.optim.Nope", "controller.optimizer"),
                     ("+controller.optimizer.nope=1", "nope")):
        with pytest.raises(ConfigError, match=why) as ei:
            stage_config(_compose("experiment=smoke", bad), "controller")
        assert "\n" not in str(ei.value) and "controller.optimizer" in str(ei.value)


def test_smoke_experiment_is_small():
    cfg = _compose("experiment=smoke")
    assert cfg.identification.series_parallel.epochs <= 10
    assert cfg.controller.epochs <= 10


@pytest.mark.parametrize("override, key", [
    ("robot.Ts=0", "robot.Ts"), ("robot.L=-1", "robot.L"), ("seed=-1", "seed"), ("dtype=float16", "dtype"),
    ("controller.lr=0", "controller.lr"), ("identification.parallel.epochs=-2", "identification.parallel.epochs"),
    ("identification.series_parallel.optimizer=rmsprop", "identification.series_parallel"),
    ("threads=0", "threads"),
])
def test_validate_names_the_key(override, key):
    cfg = _compose("experiment=smoke", override)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(cfg)


@pytest.mark.parametrize("override, key", [
    ("predictor.hidden=0", "predictor"), ("controller.model.hidden=0", "controller.model"),
    ("predictor.features=nope", "predictor"), ("excitation.n_patterns=1", "excitation"),
    ("trajectory.period=-1", "trajectory"),
])
def test_build_parts_names_the_key(override, key):
    cfg = _compose("experiment=smoke", override)
    # whichever stage catches it first (validate or build_parts) must name the key
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(cfg)
        build_parts(cfg)


# ---------------------------------------------------------------- the command line
# Bad values on the command line: tests/test_bad_inputs.py (every row in process, a subset
# through the scripts themselves).


def test_explicit_defaults_run(smoke_run):
    """The shared smoke run is the README's command line with the default groups named."""
    assert {"predictor=elman", "trajectory=lemniscate"} <= set(SMOKE_RUN_OVERRIDES)
    run_dir = smoke_run
    assert "Traceback" not in (run_dir.parent / "stderr.txt").read_text()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "ok"
    assert (run_dir / "predictor.pt").is_file() and (run_dir / "controller.pt").is_file()
