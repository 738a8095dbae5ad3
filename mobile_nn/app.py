"""Glue between a composed config and the library: validation, building, error reporting.

The only module that touches OmegaConf/Hydra objects: it validates a composed config once,
then hands the library typed objects (:class:`~mobile_nn.config.RunConfig`, built parts)."""
from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
import shutil
import sys
import traceback
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from .checkpoint import atomic_write_bytes, load_checkpoint
from .checks import is_int, is_real, reals
from .comparison import Case, compare, summarise, write_comparison
from .config import DTYPES, ControllerTraining, RunConfig
from .control import FRAMES, JACOBIANS, SELECT
from .errors import CheckpointError, ConfigError, Diverged
from .evaluation import episode_metrics, evaluate, write_episode
from .models import from_checkpoint
from .models.base import ACTIVATIONS, Controller, Predictor
from .optim import StageConfig, is_residual_optimizer
from .pipeline import Parts, run_training
from .scaling import Scaling
from .scenarios import Scenario
from .sweep import file_stamp, objective_value, record_failure
from .tb import Logger, flat_hparams
from .tracking import NeuralTracker
from .trajectories import get as get_trajectory

__all__ = ["build_parts", "validate", "run_config", "train_main", "report_errors", "group_options"]

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
STAGES = ("identification.series_parallel", "identification.parallel", "controller")
MAX_UNITS = 4096  # a hidden-by-hidden matrix of this size is already 128 MiB
_ABSENT = object()


def group_options(conf_dir: Path = CONF_DIR) -> dict[str, list[str]]:
    """Config groups and their options, read from the conf/ tree."""
    return {d.relative_to(conf_dir).as_posix(): opts for d in sorted(p for p in conf_dir.rglob("*") if p.is_dir())
            if (opts := sorted(f.stem for f in d.glob("*.yaml")))}


def hydra_group_options(conf_dir: Path = CONF_DIR) -> dict[str, list[str]]:
    """Hydra's own groups (hydra/launcher, ...) and their options: its own, its plugins' and conf/hydra/'s."""
    with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):  # restores GlobalHydra on exit
        loader, out, todo = GlobalHydra.instance().config_loader(), {}, ["hydra"]
        while todo:
            g = todo.pop()
            todo += [f"{g}/{sub}" for sub in loader.list_groups(g)]
            out[g] = sorted(loader.get_group_options(g))
    return {g: opts for g, opts in out.items() if g != "hydra"}


def check_group_overrides(argv: list[str], conf_dir: Path = CONF_DIR) -> None:
    """Reject ``group=option`` overrides naming a missing option (or Hydra group) in one line, before Hydra's."""
    groups = group_options(conf_dir)
    if any(a.lstrip("+~").startswith("hydra/") for a in argv):
        groups.update(hydra_group_options(conf_dir))
    for key, _, val in (a.partition("=") for a in argv if "=" in a and not a.startswith("-")):
        key = key.lstrip("+~")
        if key.startswith("hydra/") and key not in groups:
            raise ConfigError(f"{key} is not a config group of Hydra's; its groups: "
                              f"{', '.join(g for g in sorted(groups) if g.startswith('hydra/'))}")
        if key in groups:
            for v in val.split(","):
                v = v.strip()
                if v and v != "null" and not v.startswith(("choice(", "range(", "glob(")) and v not in groups[key]:
                    raise ConfigError(f"{key}={v!r} is not an option of config group '{key}'; "
                                      f"choose one of: {', '.join(groups[key])}")


def precheck(config_name: str, argv: list[str], conf_dir: Path = CONF_DIR) -> None:
    """Compose the config as Hydra will, turning any override error into one ConfigError line (Hydra's spans
    several). Sweeps and other flags (-m, -c job, --help, ...) are left to Hydra once the group options are checked."""
    check_group_overrides(argv, conf_dir)
    if not any(a.startswith("-") for a in argv):
        compose_config(config_name, argv, conf_dir)


def compose_config(config_name: str, overrides: list[str], conf_dir: Path = CONF_DIR, what: str = "") -> DictConfig:
    """The config Hydra composes from ``overrides``; any error as one ConfigError line after ``what``."""
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
            return compose(config_name, overrides=list(overrides))
    except Exception as e:  # ConfigCompositionException, OverrideParseException, ...
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        detail = [ln.strip() for ln in str(e.__cause__ or "").splitlines() if ln.strip()]
        # the first line and the first that says more (not the fields Hydra appends)
        extra = next((ln for ln in detail + lines[1:] if not ln.startswith(("full_key", "object_type",
                                                                              "reference_type", "To append"))), "")
        raise ConfigError(f"{what}{_first_line(e)} {extra}".strip()) from None
    finally:
        GlobalHydra.instance().clear()


def _first_line(e: BaseException) -> str:
    return next((ln.strip() for ln in str(e).splitlines() if ln.strip()), type(e).__name__)


def _need(cfg: DictConfig, keys: str | tuple[str, ...], ok: Callable[[object], bool], what: str,
          required: bool = False, optional: bool = False) -> None:
    """Raise ``ConfigError("<key>=<value>: must be <what>")`` unless ``ok(value)``, for each of ``keys``. An
    absent key passes unless ``required`` (then it is None); None passes when ``optional``."""
    for key in (keys,) if isinstance(keys, str) else keys:
        v = OmegaConf.select(cfg, key, default=None if required else _ABSENT)
        if not (v is _ABSENT or (optional and v is None) or ok(v)):
            shown = OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
            raise ConfigError(f"{key}={shown!r}: must be {what}")


def _positive(cfg: DictConfig, *keys: str, integer: bool = False, zero: bool = False, at_most: float | None = None,
              required: bool = True, optional: bool = False) -> None:
    """Each of ``keys`` must be a positive (``zero``: non-negative) finite number or integer < 2^31."""
    def ok(v):
        return ((is_int(v, 0 if zero else 1) if integer else is_real(v) and (v >= 0 if zero else v > 0))
                and (at_most is None or v <= at_most))
    what = (f"{'a non-negative' if zero else 'a positive'} {'integer' if integer else 'finite number'}"
            + ("" if at_most is None else f" <= {at_most:g}"))
    _need(cfg, keys, ok, what, required=required and not optional, optional=optional)


def _one_of(cfg: DictConfig, key: str, options, required: bool = False, optional: bool = False) -> None:
    _need(cfg, key, lambda v: isinstance(v, str) and v in options,
          f"one of {', '.join(options)}" + (" or null" if optional else ""), required, optional)


def validate(cfg: DictConfig) -> None:
    """Check every value the run depends on before any work starts; raise ConfigError naming the full key, the value
    and what is allowed. The excitation's and the trajectory's classes check their own keys, in :func:`build_parts`."""
    # every value must resolve (a bad ${...} interpolation would otherwise fail mid-run)
    try:
        OmegaConf.to_container(cfg, resolve=True)
    except Exception as e:
        key = getattr(e, "full_key", None)
        raise ConfigError(f"{key + ': ' if key else ''}{_first_line(e)}") from None

    # ---------------------------------------------------------------- run settings
    obj = cfg.get("objective", "tracking.mse")
    if not (isinstance(obj, str) and obj.startswith(("tracking.", "predictor.", "controller.", "timing_s."))):
        raise ConfigError(f"objective={obj!r}: must name a metrics.json key (tracking.*, predictor.*, "
                          f"controller.* or timing_s.*), e.g. tracking.mse")
    kind = OmegaConf.select(cfg, "controller.kind", default="neural")
    if kind != "neural":
        classical = [o for o in group_options().get("controller", []) if o != "mlp"]
        if isinstance(kind, str) and kind in classical:
            raise ConfigError(f"controller={kind!r} is a classical controller and needs no training; "
                              f"run it with scripts/evaluate.py controller={kind}")
        raise ConfigError(f"controller.kind={kind!r}: must be 'neural' to train "
                          f"(classical controllers {', '.join(classical)} run in scripts/evaluate.py)")
    _need(cfg, "seed", lambda v: type(v) is int and 0 <= v < 2 ** 63, "a non-negative integer", required=True)
    _one_of(cfg, "dtype", DTYPES, required=True)
    _need(cfg, "debug.kill_after", lambda v: isinstance(v, str) and re.fullmatch(
        r"(series_parallel|parallel|controller):\d+", v), "null or '<stage>:<epoch>' with stage series_parallel, "
          "parallel or controller and epoch an integer >= 0", optional=True)
    # controller.adapt*: used by scripts/evaluate.py, checked here so that a run's config.yaml is valid as a whole
    _need(cfg, ("progress", "figures", "controller.adapt"), lambda v: isinstance(v, bool), "true or false")
    # which feature / input names exist depends on the model (its constructor checks)
    _need(cfg, ("predictor.name", "predictor.features", "controller.model.name", "controller.model.inputs"),
          lambda v: isinstance(v, str) and v, "a name (a non-empty string)")
    for key, options in (("predictor.activation", ACTIVATIONS), ("predictor.target", ("increment", "absolute")),
                         ("controller.model.activation", ACTIVATIONS), ("controller.frame", FRAMES),
                         ("controller.jacobian", JACOBIANS), ("controller.select", SELECT),
                         ("controller.adapt_optimizer", ("adam", "sgd")),
                         ("controller.adapt_error", ("measured", "model"))):
        _one_of(cfg, key, options)

    # ---------------------------------------------------------------- numbers (the rest of excitation: HybridPRBS)
    _positive(cfg, "threads", "validation_sequences", "excitation.n_patterns", "excitation.n_sequences",
              "controller.train_robots", integer=True)
    _positive(cfg, "population", "controller.horizon", "identification.restarts", "identification.restart_epochs",
              "controller.restarts", "controller.restart_epochs", integer=True, required=False)
    _positive(cfg, "predictor.hidden", "controller.model.hidden", integer=True, at_most=MAX_UNITS)
    _positive(cfg, "robot.L", "robot.Ts", "controller.train_periods")
    _positive(cfg, "predictor.init_scale", "controller.model.init_scale", "controller.adapt_lr", required=False)
    _positive(cfg, "controller.q0_weight", required=False)
    _positive(cfg, "predictor.context_gain_max", "controller.v_max", optional=True)
    _positive(cfg, "checkpoint.every", "controller.adapt_delay", integer=True, zero=True, required=False)
    _positive(cfg, "controller.smoothness_weight", zero=True, required=False)
    _need(cfg, ("predictor.alpha_range", "predictor.beta_range"), lambda v: reals(v, 2) and 0.0 <= v[0] <= v[1] <= 1.0,
          "[lo, hi] with 0 <= lo <= hi <= 1")
    _need(cfg, "controller.start_noise", lambda v: reals(v, 3) and min(v) >= 0,
          "three non-negative numbers (m, m, rad)", required=True)

    # ---------------------------------------------------------------- training stages
    for stage in STAGES:
        _positive(cfg, f"{stage}.epochs", integer=True, zero=True)
        _positive(cfg, f"{stage}.lr")
        stage_config(cfg, stage, population=int(cfg.get("population", 1) or 1))


def stage_config(cfg: DictConfig, key: str, population: int = 1) -> StageConfig:
    """The training stage at ``key``, its optimiser built from its ``_target_`` node and
    tried on a dummy parameter, so a bad class or argument fails here in one line."""
    _need(cfg, f"{key}.optimizer", lambda v: OmegaConf.is_dict(v) and "_target_" in v,
          "a node with _target_ and _partial_: true, e.g. {_target_: torch.optim.Adam, _partial_: true}",
          required=True)
    d = OmegaConf.select(cfg, key)
    node = d.optimizer
    try:
        factory = instantiate(node, _partial_=True)
        probe = factory([torch.zeros(1, requires_grad=True)], lr=float(d.get("lr", 1.0)))
    except Exception as e:  # InstantiationException wraps the class's own error
        first = _first_line(e.__cause__ or e)
        # name the node's keys the message is about (the class's arguments, or its _target_)
        named = sorted((first.find(str(k)), f"{key}.optimizer.{k}") for k in node if k not in ("_target_", "_partial_")
                       and re.search(rf"\b{re.escape(str(k))}\b", first))
        where = ", ".join(n for _, n in named) or f"{key}.optimizer{'._target_' if 'target' in first.lower() else ''}"
        raise ConfigError(f"{where}: {first}") from None
    if not hasattr(probe, "step") or not hasattr(probe, "param_groups"):
        raise ConfigError(f"{key}.optimizer: {node._target_} is not an optimiser (no step / param_groups)")
    plain = {k: v for k, v in OmegaConf.to_container(d, resolve=True).items()
             if k in StageConfig.__dataclass_fields__ and k != "optimizer"}
    try:
        sc = StageConfig(optimizer=factory, **plain)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{key}.{e}") from None
    if key == "controller" and sc.error_units != "network":
        raise ConfigError(f"{key}.error_units: identification stages only (the controller's loss is eq. 32's)")
    for k in ("horizon", "q0_weight") if key == "controller" and sc.mode != "batched" else ():  # per-pattern: 1 step
        if cfg.controller.get(k, 1) != 1:
            raise ConfigError(f"controller.{k}={cfg.controller[k]!r}: needs controller.mode=batched, not {sc.mode}")
    if key == "controller" and sc.patience is not None:
        raise ConfigError(f"{key}.patience: identification stages only (the controller stops at stop_at_mse)")
    if sc.gradient == "full" and sc.mode != "batched":
        raise ConfigError(f"{key}.gradient=full needs {key}.mode=batched (per-pattern steps truncate by design)")
    residual, lbfgs = is_residual_optimizer(probe), isinstance(probe, torch.optim.LBFGS)
    if (residual or lbfgs) and sc.mode != "batched":
        raise ConfigError(f"{key}.optimizer: {node._target_} takes whole-batch steps; it needs {key}.mode=batched")
    if residual and key == "controller" and cfg.controller.get("frame", "exact") != "exact":
        raise ConfigError(f"{key}.optimizer: {node._target_} minimises residuals; controller.frame=literal "
                          f"(eq. 42/48's surrogate) needs a gradient optimiser (torch.optim)")
    if lbfgs and population > 1:
        raise ConfigError(f"{key}.optimizer: torch.optim.LBFGS would run one line search for all {population} "
                          f"members; use mobile_nn.lm.LevenbergMarquardt or a first-order optimiser")
    return sc


def run_config(cfg: DictConfig) -> RunConfig:
    """The validated config as the typed settings the library sees."""
    c = cfg.controller
    population = int(cfg.get("population", 1) or 1)
    # each field from the key of its name, as the type of its default (horizon 2.0 -> 2)
    ctrl = ControllerTraining(stage=stage_config(cfg, "controller", population), **{
        f.name: type(f.default)(c.get(f.name, f.default)) for f in dataclasses.fields(ControllerTraining)
        if f.name != "stage"})
    plain = OmegaConf.to_container(cfg, resolve=True)
    keep = ("seed", "predictor", "controller", "identification", "excitation", "trajectory", "robot")
    return RunConfig(seed=int(cfg.seed), population=population, dtype=cfg.get("dtype", "float64"),
                     threads=int(cfg.get("threads", 1)), progress=bool(cfg.get("progress", True)),
                     figures=bool(cfg.get("figures", True)),
                     validation_sequences=int(cfg.get("validation_sequences", 1)),
                     checkpoint_every=int((cfg.get("checkpoint") or {}).get("every", 25)),
                     kill_after=(cfg.get("debug") or {}).get("kill_after"),
                     restarts=int(cfg.identification.get("restarts", 1)),
                     restart_epochs=int(cfg.identification.get("restart_epochs", 10)),
                     series_parallel=stage_config(cfg, "identification.series_parallel", population),
                     parallel=stage_config(cfg, "identification.parallel", population), controller=ctrl,
                     hparams=flat_hparams({k: plain[k] for k in keep if k in plain}))


def build_parts(cfg: DictConfig):
    """Instantiate robot, excitation, trajectory and the model factories."""
    build = lambda key: _instantiate(cfg, key)  # noqa: E731
    parts = Parts(robot=build("robot"), excitation=build("excitation"), trajectory=build("trajectory"),
                  make_predictor=build("predictor"), make_controller=build("controller.model"))
    # build once to surface constructor errors (sizes, names) before any work starts
    box = parts.excitation.box or ((-1.0, -1.0, -3.2), (1.0, 1.0, 3.2))  # units only matter here
    sc = Scaling.from_design(parts.excitation.u_range, box, parts.robot.Ts, parts.robot.L)
    for key, factory in (("predictor", parts.make_predictor), ("controller.model", parts.make_controller)):
        try:
            factory(scaling=sc)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{key}: {e}") from None
    return parts


def _cleanup_empty_run(out_dir: Path) -> None:
    """Remove a run dir that holds nothing but what Hydra wrote before validation failed."""
    hydra_only = {".hydra", "train.log", "evaluate.log", "compare.log"}
    if out_dir.is_dir() and {p.name for p in out_dir.iterdir()} <= hydra_only:
        shutil.rmtree(out_dir, ignore_errors=True)


def report_errors(fn: Callable[[], float], out_dir: Path, multirun: bool = False) -> float:
    """Run ``fn``; turn known errors into one line on stderr and a non-zero exit. In a multirun job every failure,
    expected or not, returns an infinite objective (the sweep goes on) and is recorded in the kept job dir's
    metrics.json (``status`` config_error | diverged | error, ``error``, ``objective: Infinity``) for the summary."""
    full = os.environ.get("HYDRA_FULL_ERROR") == "1"
    before = file_stamp(Path(out_dir) / "metrics.json") if multirun else None
    try:
        return fn()
    except (ConfigError, CheckpointError, Diverged) as e:
        config = isinstance(e, ConfigError)
        if multirun:
            status = "config_error" if config else "diverged" if isinstance(e, Diverged) else "error"
            record_failure(out_dir, status, str(e), since=before)
        elif config:
            _cleanup_empty_run(out_dir)
        if full:
            raise
        print(f"error: {e}", file=sys.stderr)
        if multirun:
            return math.inf
        sys.exit(2 if config else 3)
    except Exception as e:  # unexpected: a single run shows the traceback; a sweep job is recorded
        if not multirun:
            raise
        tb = traceback.format_exc()
        record_failure(out_dir, "error", f"{type(e).__name__}: {e}", since=before, traceback=tb)
        if full:
            raise
        print(tb, end="", file=sys.stderr)
        return math.inf


def train_main(cfg: DictConfig, out_dir: str | Path) -> float:
    """What ``scripts/train.py`` runs: validate, build, train, return the objective."""
    out = Path(out_dir)
    resume = cfg.get("resume")
    if resume is not None:
        # continue that run in its own dir with its own resolved config
        run = Path(str(resume))
        if not (run / "config.yaml").is_file():
            raise ConfigError(f"resume={resume}: not a training run dir (no config.yaml)")
        _cleanup_empty_run(out)
        out, cfg = run, OmegaConf.load(run / "config.yaml")
        cfg.resume = None
        if "debug" in cfg:
            cfg.debug.kill_after = None  # a fault injected into the first attempt is not repeated
    validate(cfg)
    parts, settings = build_parts(cfg), run_config(cfg)
    if resume is None:
        atomic_write_bytes(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True).encode())
    metrics = run_training(parts, settings, out, resume=resume is not None)
    return objective_value(metrics, cfg.get("objective", "tracking.mse"))


def _instantiate(cfg: DictConfig, key: str):
    node = OmegaConf.select(cfg, key)
    if node is None:
        raise ConfigError(f"{key} is missing")
    try:
        return instantiate(node, _convert_="all")
    except Exception as e:  # InstantiationException wraps the constructor's own error
        raise ConfigError(f"{key}: {_first_line(e.__cause__ or e)}") from None


def load_run_models(run_dir: str | Path):
    """predictor and controller of a training run dir, rebuilt from their checkpoints."""
    run = Path(run_dir)
    if not run.is_dir():
        raise CheckpointError(f"run={run}: no such run directory")
    predictor, controller = (from_checkpoint(load_checkpoint(path), path)
                             for path in (run / "predictor.pt", run / "controller.pt"))
    if not (isinstance(predictor, Predictor) and isinstance(controller, Controller)):
        raise CheckpointError(f"run={run}: predictor.pt / controller.pt hold the wrong kinds of model")
    return predictor, controller


def make_tracker(cfg: DictConfig, run_dir, name: str | None = None, key: str = "controller"):
    """The TrackingController that ``cfg.<key>`` describes (``cfg`` is the root, for e.g. ``${robot.L}``)."""
    ccfg = OmegaConf.select(cfg, key)
    kind = ccfg.get("kind", "neural")
    if kind == "neural":
        if run_dir is None:
            raise ConfigError("run=null: the neural controller needs run=<training run dir>")
        predictor, controller = load_run_models(run_dir)
        given = ("adapt_lr", "adapt_optimizer", "frame", "adapt_error", "adapt_delay")
        try:  # NeuralTracker checks its arguments (the ones not given take its defaults)
            return NeuralTracker(controller, predictor, adapt=bool(ccfg.get("adapt", False)), name=name,
                                 **{k: ccfg[k] for k in given if k in ccfg})
        except ValueError as e:
            raise ConfigError(str(e)) from None
    tracker = _instantiate(cfg, f"{key}.tracker")
    if name:
        tracker.name = name
    return tracker


def evaluate_main(cfg: DictConfig, out_dir: str | Path) -> float:
    """What ``scripts/evaluate.py`` runs; returns tracking.mse."""
    out = Path(out_dir)
    _one_of(cfg, "dtype", DTYPES, required=True)
    _positive(cfg, "robot.L", "robot.Ts")
    _positive(cfg, "threads", integer=True)
    _need(cfg, ("progress", "figures", "animate", "controller.adapt"), lambda v: isinstance(v, bool),
          "true or false", optional=True)  # the neural controller's other keys: make_tracker
    robot, trajectory, scenario = (_instantiate(cfg, key) for key in ("robot", "trajectory", "scenario"))
    if getattr(trajectory, "name", "") == "mixed":
        raise ConfigError("trajectory=mixed is for training; evaluate on a named trajectory")
    torch.set_num_threads(int(cfg.get("threads", 1)))
    tracker = make_tracker(cfg, cfg.get("run"))
    atomic_write_bytes(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True).encode())
    ep = evaluate(tracker, robot, trajectory, scenario, dtype=DTYPES[cfg.dtype], progress=bool(cfg.progress))
    metrics = {**episode_metrics(ep), "controller": tracker.name, "trajectory": trajectory.name,
               "scenario": scenario.name, "run": None if cfg.get("run") is None else str(cfg.run)}
    logger = Logger(out / "tb")
    try:
        write_episode(out, ep, metrics, logger, figures=bool(cfg.figures), animate=bool(cfg.animate))
        logger.hparams(flat_hparams(OmegaConf.to_container(cfg, resolve=True)),
                       {k.replace(".", "/", 1): v for k, v in metrics.items() if k.startswith("tracking.")})
    finally:
        logger.close()
    return float(metrics["tracking.mse"]) if metrics["status"] == "ok" else math.inf


def compare_main(cfg: DictConfig, out_dir: str | Path) -> float:
    """What ``scripts/compare.py`` runs: train missing neural runs, compare, write tables."""
    out = Path(out_dir)
    names = list(cfg.controllers)
    ctrl_dir = CONF_DIR / "controller"
    known = sorted(["neural", "neural_adaptive"] + [o for o in group_options()["controller"] if o != "mlp"])
    for n in names:
        if n not in known:
            raise ConfigError(f"controllers: unknown controller {n!r}; choose from {', '.join(known)}")
    cases, variant, adaptive = [], {}, {}
    for s in cfg.scenarios:
        if s not in cfg.scenario_defs:
            raise ConfigError(f"scenarios: unknown scenario {s!r}; defined: {', '.join(cfg.scenario_defs)}")
        plain = OmegaConf.to_container(cfg.scenario_defs[s], resolve=True)
        try:
            cases.append(Case(s, get_trajectory(plain.get("trajectory"), **(plain.get("params") or {})),
                              Scenario(name=s, **(plain.get("knobs") or {}))))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"scenario_defs.{s}: {e}") from None
        extra = plain.get("train_overrides") or []
        if not (isinstance(extra, list) and all(isinstance(o, str) for o in extra)):
            raise ConfigError(f"scenario_defs.{s}.train_overrides: must be a list of override strings")
        variant[s] = tuple(extra)  # the neural runs this scenario is evaluated with
        adaptive[s] = plain.get("neural_adaptive") or {}
        if not isinstance(adaptive[s], dict):
            raise ConfigError(f"scenario_defs.{s}.neural_adaptive: must be a mapping of controller keys")
    mlp = OmegaConf.load(ctrl_dir / "mlp.yaml")
    for where, over in [("neural_adaptive", cfg.neural_adaptive)] + [
            (f"scenario_defs.{s}.neural_adaptive", a) for s, a in adaptive.items()]:
        unknown = sorted(set(over) - set(mlp))  # a misspelt key would be ignored: not the run asked for
        if unknown:
            raise ConfigError(f"{where}.{unknown[0]}: not a key of conf/controller/mlp.yaml")
    seeds = [int(x) for x in cfg.seeds]
    if not seeds:
        raise ConfigError("seeds: needs at least one seed")
    torch.set_num_threads(1)

    # neural runs: given, or trained here with the default recipe and that seed; a scenario
    # with train_overrides (an actuator bound, say) gets runs trained with them too
    given = list(cfg.get("runs") or [])
    if len(given) > len(seeds):
        raise ConfigError(f"runs: {len(given)} run dirs for {len(seeds)} seeds")
    runs = {(seeds[i], ()): Path(str(v)) for i, v in enumerate(given)}
    if any(n.startswith("neural") for n in names):
        for extra in dict.fromkeys(variant[c.name] for c in cases):
            tag = "".join(f"_{o}" for o in extra).replace("/", "-")
            for seed in (s for s in seeds if (s, extra) not in runs):
                overrides = [*cfg.train_overrides, *extra, f"seed={seed}", "figures=false",
                             f"progress={str(bool(cfg.progress)).lower()}"]
                tcfg = compose_config("config", overrides, what="train_overrides: ")
                run_dir = out / "train" / f"seed{seed}{tag}"
                print(f"training the neural controller, seed {seed}{' ' + ' '.join(extra) if extra else ''} "
                      f"-> {run_dir}", flush=True)
                train_main(tcfg, run_dir)
                runs[seed, extra] = run_dir

    root = OmegaConf.create({"robot": OmegaConf.to_container(cfg.robot, resolve=True)})
    classical = {n: OmegaConf.load(ctrl_dir / f"{n}.yaml") for n in names if not n.startswith("neural")}

    def make(name, seed, case):
        if name.startswith("neural"):
            adapting = (cfg.neural_adaptive, adaptive[case.name]) if name == "neural_adaptive" else ()
            run, c = runs[seed, variant[case.name]], OmegaConf.merge(mlp, {"adapt": False}, *adapting)
        else:
            run, c = None, classical[name].copy()
            if cfg.tell_classical_v_max and case.scenario.v_max is not None and "v_max" in c.tracker:
                c.tracker.v_max = case.scenario.v_max
        return make_tracker(OmegaConf.merge(root, {"controller": c}), run, name=name)

    robot = _instantiate(cfg, "robot")
    results, episodes = compare({n: functools.partial(make, n) for n in names}, cases, seeds, robot,
                                progress=(lambda s: print(s, flush=True)) if cfg.progress else None)
    rows = summarise(results)
    header = (f"Controllers on each scenario, mean ± std over seeds {seeds} "
              f"(neural: one training run per seed; scenario noise seeded the same).\n\n")
    write_comparison(out, rows, results, episodes, header)
    atomic_write_bytes(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True).encode())
    return float(np.mean([r["tracking_mse_mean"] for r in rows]))
