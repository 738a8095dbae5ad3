"""population=N: N seeds trained as one batched run (vmap over the stacked members), each
member the single run with its seed.

Member i starts from the very data and initial weights of the single run with seed
``seed + i`` (checked bit for bit). Its updates are the single run's up to rounding: vmap
batches the members' matrix products, which round differently in the last bits. Over the
first updates of every stage that stays within 1e-9 relative in float64 (seen: <= 7.5e-12),
checked in process for the default recipe and for the variants that take other code paths.
Over a whole run the training can amplify it: Levenberg-Marquardt with a small damping
on a flat stretch of the loss magnifies a last-bit difference ~10x per step (an earlier
default recipe, pose inputs and no multi-start, ended a smoke run with a member 1.3e-3
relative from its single run on seed 8). With the current default the members of a whole
smoke run agree with their single runs to <= 1.1e-11 (seeds 4-8), and the end-to-end
comparisons allow 1e-6: far above rounding, far below any difference between seeds
(O(1)); integers are compared exactly. Past 1e-6, either the batching is wrong or the
recipe has become that sensitive, and either is worth knowing. These runs are float64
(the default dtype is float32, whose rounding is 2^29 times coarser; docs/sweeps.md says
how far float32 members and single runs agree).
"""
import dataclasses
import json

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from _util import REPO, once_per_session
from mobile_nn.app import build_parts, run_config, train_main, validate
from mobile_nn.control import train_controller
from mobile_nn.identification import train_predictor
from mobile_nn.members import Members
from mobile_nn.pipeline import build_member
from mobile_nn.signals import ExcitationData

E2E_REL = 1e-6  # a whole run, see the module docstring
STEP_REL = {torch.float64: 1e-9, torch.float32: 1e-5}  # the first updates (float32: ~100 eps of 1.2e-7)
# Levenberg-Marquardt in float32 solves J^T J in float32, whose condition number magnifies a
# last-bit difference in J: compared over its first accepted step only (two epochs: in
# float32 the first step from these seeds' initial weights is refused), to 1e-3 (seen:
# 5e-5 after that step, 1e-3 after five)
LM_FLOAT32_FIRST_STEP_REL = 1e-3


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        # float64, the precision these comparisons are stated in (the default is float32)
        return compose("config", overrides=["experiment=smoke", "dtype=float64", "figures=false", "progress=false",
                                            *overrides])


def _numeric(m):
    return {k: v for k, v in m.items() if k.startswith(("tracking.", "predictor.", "controller."))
            and isinstance(v, (int, float)) and not isinstance(v, bool)}


def _same_run(got: dict, want: dict) -> list[str]:
    """Keys whose values differ: integers exactly, floats beyond E2E_REL."""
    got, want = _numeric(got), _numeric(want)
    assert set(got) == set(want), set(got) ^ set(want)
    return [k for k, v in want.items()
            if (got[k] != v if isinstance(v, int) else abs(got[k] - v) > E2E_REL * abs(v))]


# ---------------------------------------------------------------- in process: the members' starts and first updates
def _setup(*overrides, population=2, seed=7):
    cfg = _compose(f"population={population}", f"seed={seed}", *overrides)
    validate(cfg)
    return build_parts(cfg), run_config(cfg)


def _stack_data(ds):
    return ExcitationData(torch.stack([d.u for d in ds]), torch.stack([d.q for d in ds]), ds[0].trials)


def test_members_start_from_the_single_runs_data_and_weights():
    parts, rc = _setup(population=3, seed=4)
    assert rc.restarts > 1 and rc.controller.restarts > 1  # the start candidates are compared too
    ms = [build_member(parts, rc, s) for s in rc.seeds]
    data = _stack_data([m.data for m in ms])
    # how the run stacks them: every member's predictor and controller candidates
    cands = Members([p for m in ms for p in m.predictors])
    ctrls = Members([c for m in ms for c in m.controllers])
    kc = rc.controller.restarts
    assert cands.stacked and cands.n == 3 * rc.restarts and ctrls.n == 3 * kc
    for i, s in enumerate(rc.seeds):
        one = build_member(parts, dataclasses.replace(rc, seed=s, population=1), s)
        assert torch.equal(data.u[i], one.data.u) and torch.equal(data.q[i], one.data.q)
        assert torch.equal(ms[i].validation.q, one.validation.q)
        assert torch.equal(ms[i].ref_train.q_ext, one.ref_train.q_ext) and torch.equal(ms[i].q0_train, one.q0_train)
        pairs = ([(ctrls, i * kc + j, c) for j, c in enumerate(one.controllers)]
                 + [(cands, i * rc.restarts + j, p) for j, p in enumerate(one.predictors)])
        for members, row, model in pairs:
            sd = members.state_dict()
            for k, v in model.state_dict().items():
                assert torch.equal(sd[k][row], v), (s, row, k)
    assert not torch.equal(data.u[0], data.u[1])  # the seeds' draws differ


def _rel(a, b):
    return float((a - b).abs().max() / b.abs().max())


def _first_updates(parts, rc, stage: str, epochs: int = 5):
    """Train ``stage`` for ``epochs`` epochs of one update each from the initial weights, as a
    population and as each member's single run; the worst relative difference of the
    trained parameters and of the recorded MSEs. (keep_best off: restoring the best epoch
    could hand back the initial weights, and the comparison would check nothing.)"""
    if stage == "controller":
        cc = rc.controller
        cfg = dataclasses.replace(cc.stage, epochs=epochs, updates_per_epoch=1, stop_at_mse=None, keep_best=False)

        def train(ms, stacked):
            c = Members([m.controllers[0] for m in ms], stacked)
            p = Members([m.predictors[0] for m in ms], stacked)
            stack = (lambda xs: torch.stack(xs)) if stacked else (lambda xs: xs[0])
            res = train_controller(c, p if cc.jacobian == "predictor" else None, parts.robot,
                                   stack([m.ref_train.q_ext for m in ms]), stack([m.q0_train for m in ms]),
                                   ms[0].ref_train.n_steps, cfg, frame=cc.frame, jacobian=cc.jacobian,
                                   progress=False, horizon=cc.horizon)
            return c, res
    else:
        base = rc.series_parallel if stage == "series_parallel" else rc.parallel
        cfg = dataclasses.replace(base, epochs=epochs, updates_per_epoch=1, keep_best=False)

        def train(ms, stacked):
            p = Members([m.predictors[0] for m in ms], stacked)
            data = _stack_data([m.data for m in ms]) if stacked else ms[0].data
            return p, train_predictor(p, data, cfg, parallel=stage == "parallel", stage=stage, progress=False)

    pop, res = train([build_member(parts, rc, s) for s in rc.seeds], True)
    worst_w = worst_h = 0.0
    for i, s in enumerate(rc.seeds):
        start = Members([build_member(parts, rc, s).controllers[0] if stage == "controller"
                         else build_member(parts, rc, s).predictors[0]]).state_dict()
        one, r1 = train([build_member(parts, rc, s)], False)
        assert any(not torch.equal(v, start[k]) for k, v in one.state_dict().items()), "nothing was trained"
        for k, v in one.params.items():
            worst_w = max(worst_w, _rel(pop.params[k][i].detach(), v.detach()))
        h, h1 = torch.tensor(res.history[i]), torch.tensor(r1.history[0])
        assert h.shape == h1.shape == (epochs,)
        worst_h = max(worst_h, _rel(h, h1))
    return worst_w, worst_h


STAGES = ["series_parallel", "parallel", "controller"]


# The controller's Levenberg-Marquardt steps are full Gauss-Newton steps through the closed
# loop, so the last-bit differences of the batched and the unbatched solves grow fast:
# measured (seed 7/8, this test's untrained predictor, robots still driving off) 7e-14 after
# one update, 2e-8 after two, and at the third a member's accept/reject can flip; with an
# identified predictor 7e-9 after five. So the stated tolerance holds for the first update;
# the first-order controller recipe is held to it for five (test below).
LM_CONTROLLER_UPDATES = 1


@pytest.mark.parametrize("stage", STAGES)
def test_first_updates_of_a_member_are_the_single_runs(stage):
    # the default recipe: Levenberg-Marquardt, then Adam, then Levenberg-Marquardt through the predictor
    parts, rc = _setup()
    w, h = _first_updates(parts, rc, stage, epochs=LM_CONTROLLER_UPDATES if stage == "controller" else 5)
    assert w <= STEP_REL[torch.float64] and h <= STEP_REL[torch.float64], (w, h)


VARIANTS = {
    # the paper's rule: a plain SGD step after every pattern / control step (1 epoch: 80 updates)
    "per-pattern-sgd": ("identification=paper", "controller/optimizer=sgd", "controller.horizon=1",
                        "controller.mode=per_pattern", "controller.lr=0.05"),
    # the paper's pose inputs (the default is cos/sin of the heading) and other activations
    "pose-tanh": ("predictor.features=pose", "predictor.activation=tanh", "controller.model.activation=tanh"),
    # the H-step loss through the plant's own Jacobian
    "horizon-plant": ("controller.horizon=2", "jacobian=plant", "controller/optimizer=adam", "controller.lr=0.015",
                      "controller.updates_per_epoch=20"),
    # absolute-pose inputs, the literal frame, float32
    "paper-inputs-float32": ("controller.model.inputs=paper", "controller.frame=literal", "dtype=float32",
                             "controller/optimizer=adam", "controller.lr=0.015", "controller.updates_per_epoch=20"),
    # a first-order controller optimiser through the predictor (five updates)
    "adam-controller": ("controller/optimizer=adam", "controller.lr=0.015", "controller.updates_per_epoch=20"),
    # other predictors: their populations are batched too
    "chord-feedforward": ("experiment=any_trajectory",),
    "gru": ("predictor=gru",),
    "narx": ("predictor=narx",),
}


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_first_updates_of_a_member_are_the_single_runs_for_other_variants(variant):
    parts, rc = _setup(*VARIANTS[variant])
    tol = STEP_REL[rc.torch_dtype]
    stages = {"per-pattern-sgd": STAGES, "paper-inputs-float32": STAGES, "horizon-plant": ["controller"],
              "adam-controller": ["controller"], "chord-feedforward": ["controller"]}.get(
        variant, ["series_parallel", "parallel"])
    for stage in stages:
        epochs, t = (1 if variant == "per-pattern-sgd" else 5), tol
        if variant == "chord-feedforward":  # its Levenberg-Marquardt steps amplify last-bit differences
            epochs = LM_CONTROLLER_UPDATES  # faster still (docs/known-gaps.md): the first update only
        if variant == "paper-inputs-float32" and stage == "series_parallel":
            epochs, t = 2, LM_FLOAT32_FIRST_STEP_REL
        w, h = _first_updates(parts, rc, stage, epochs=epochs)
        assert w <= t and h <= t, (stage, w, h)


def test_first_updates_with_two_threads_are_the_one_thread_single_runs():
    # at the default data size (20 x 125 patterns) a population's stacked tensors are big
    # enough for torch's intra-op threads; the members must still be the one-thread runs
    parts, rc = _setup("excitation.n_sequences=20", "excitation.n_patterns=125", "excitation.batch=20000")
    ms = [build_member(parts, rc, s) for s in rc.seeds]
    cfg = dataclasses.replace(rc.series_parallel, epochs=2, updates_per_epoch=1, keep_best=False)
    pop = Members([m.predictors[0] for m in ms])
    torch.set_num_threads(2)  # conftest's fixture puts it back to one
    res = train_predictor(pop, _stack_data([m.data for m in ms]), cfg, parallel=False, stage="sp", progress=False)
    torch.set_num_threads(1)
    for i, s in enumerate(rc.seeds):
        one = Members([build_member(parts, rc, s).predictors[0]])
        r1 = train_predictor(one, ms[i].data, cfg, parallel=False, stage="sp", progress=False)
        for k, v in one.params.items():
            assert _rel(pop.params[k][i].detach(), v.detach()) <= STEP_REL[torch.float64], k
        assert res.history[i] == pytest.approx(r1.history[0], rel=STEP_REL[torch.float64])


def test_member_that_reaches_stop_at_mse_stops_alone():
    # a threshold some members reach before others: each stops at its own epoch, with its
    # single run's weights and numbers (the controllers train through predictors identified
    # by the single runs, the same ones for the population and for each single run)
    # (the first-order recipe: this checks the per-member stopping, not the optimiser)
    parts, rc = _setup("controller.epochs=8", "controller/optimizer=adam", "controller.lr=0.015", "controller.horizon=1",
                       "controller.updates_per_epoch=20", "controller.schedule=cosine", "controller.lr_final=0.02",
                       population=3, seed=4)
    trained = {}
    for s in rc.seeds:
        p = Members([build_member(parts, rc, s).predictors[0]])
        data = build_member(parts, rc, s).data
        train_predictor(p, data, rc.series_parallel, parallel=False, stage="sp", progress=False)
        train_predictor(p, data, rc.parallel, parallel=True, stage="par", progress=False)
        trained[s] = p.module.state_dict()
    cc = rc.controller
    cfg = dataclasses.replace(cc.stage, stop_at_mse=1.0)

    def train(seeds, stacked):
        ms = [build_member(parts, rc, s) for s in seeds]
        for m, s in zip(ms, seeds):
            m.predictors[0].load_state_dict(trained[s])
        c, p = Members([m.controllers[0] for m in ms], stacked), Members([m.predictors[0] for m in ms], stacked)
        stack = (lambda xs: torch.stack(xs)) if stacked else (lambda xs: xs[0])
        return c, train_controller(c, p, parts.robot, stack([m.ref_train.q_ext for m in ms]),
                                   stack([m.q0_train for m in ms]), ms[0].ref_train.n_steps, cfg,
                                   progress=False, horizon=cc.horizon)

    pop, res = train(rc.seeds, True)
    epochs = []
    for i, s in enumerate(rc.seeds):
        one, r1 = train([s], False)
        epochs.append(len(r1.history[0]))
        assert len(res.history[i]) == len(r1.history[0]), (s, res.history[i], r1.history[0])
        assert res.history[i] == pytest.approx(r1.history[0], rel=STEP_REL[torch.float64])
        for k, v in one.params.items():
            assert _rel(pop.params[k][i].detach(), v.detach()) <= STEP_REL[torch.float64], (s, k)
    assert len(set(epochs)) > 1, epochs  # otherwise this test checks nothing new


# ---------------------------------------------------------------- end to end: a whole run with population=3
@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A population of 3 and the single runs of its seeds (in process: train_main on the
    composed config, as scripts/train.py calls it)."""
    def make(root):
        over = ("controller.epochs=6", "controller.restarts=2", "controller.restart_epochs=2")  # restarts too
        train_main(_compose(*over, "population=3", "seed=4"), root / "pop")
        for s in (4, 5, 6):
            train_main(_compose(*over, f"seed={s}"), root / f"single_{s}")

    root = once_per_session(tmp_path_factory, "population_runs", make)
    singles = {s: json.loads((root / f"single_{s}" / "metrics.json").read_text()) for s in (4, 5, 6)}
    return root / "pop", json.loads((root / "pop" / "metrics.json").read_text()), singles


def test_members_equal_single_runs(runs):
    _, m, singles = runs
    assert m["status"] == "ok"
    assert m["population.size"] == 3
    assert m["population.seeds"] == [4, 5, 6]
    assert len(m["population.per_seed"]) == 3
    for row, s in zip(m["population.per_seed"], (4, 5, 6)):
        assert row["seed"] == s and row["status"] == "ok"
        assert row["controller.restart_choice"] == singles[s]["controller.restart_choice"], s
        assert _same_run(row, singles[s]) == [], s
        # ... and not another seed's run
        for other in {4, 5, 6} - {s}:
            assert _same_run(row, singles[other]), (s, other)


def test_summary_keys(runs):
    _, m, singles = runs
    rows = m["population.per_seed"]
    track = [k for k in singles[4] if k.startswith("tracking.") and isinstance(singles[4][k], float)]
    assert track
    for k in track:
        vals = np.array([r[k] for r in rows])  # the summary is of the members' own numbers
        assert m[f"population.{k}.mean"] == pytest.approx(vals.mean(), rel=1e-12, abs=1e-15)
        assert m[f"population.{k}.std"] == pytest.approx(vals.std(), rel=1e-9, abs=1e-15)
        assert m[f"population.{k}.min"] == vals.min() and m[f"population.{k}.max"] == vals.max()
        single = [singles[s][k] for s in (4, 5, 6)]
        assert m[f"population.{k}.mean"] == pytest.approx(sum(single) / 3, rel=E2E_REL)
    # the top-level metrics are member 0's
    assert {k: m[k] for k in _numeric(rows[0])} == _numeric(rows[0])


def test_outputs(runs):
    pop, _, _ = runs
    for name in ("predictor.pt", "controller.pt", "rollout.npz", "population_models.pt"):
        assert (pop / name).is_file(), name
    models = torch.load(pop / "population_models.pt", weights_only=True)
    assert models["seeds"] == [4, 5, 6]
    assert len(models["predictor"]) == len(models["controller"]) == 3
    assert all((pop / "members" / str(i) / "metrics.json").is_file() for i in range(3))
    # the top-level files are member 0's
    for name in ("predictor.pt", "controller.pt"):
        a = torch.load(pop / name, weights_only=True)["state_dict"]
        b = torch.load(pop / "members" / "0" / name, weights_only=True)["state_dict"]
        assert all(torch.equal(a[k], b[k]) for k in b)


def test_untrained_members_are_the_single_runs_bit_for_bit(tmp_path):
    # with every stage at 0 epochs (and the run's own draw as the only start) the saved models
    # are the initial ones: the population's members must hold exactly the single runs' weights
    zero = ("identification.series_parallel.epochs=0", "identification.parallel.epochs=0", "controller.epochs=0",
            "identification.restarts=1")
    train_main(_compose(*zero, "population=2", "seed=7"), tmp_path / "pop")
    for i, s in enumerate((7, 8)):
        train_main(_compose(*zero, f"seed={s}"), tmp_path / f"s{s}")
        for name in ("predictor.pt", "controller.pt"):
            a = torch.load(tmp_path / "pop" / "members" / str(i) / name, weights_only=True)
            b = torch.load(tmp_path / f"s{s}" / name, weights_only=True)
            assert a["metadata"] == b["metadata"]
            assert a["state_dict"].keys() == b["state_dict"].keys()
            assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in b["state_dict"]), (s, name)


def test_tensorboard_has_member0_curves_population_spread_and_hparams(runs):
    from tensorboard.backend.event_processing import event_accumulator as ea

    pop, _, _ = runs
    files = sorted((pop / "tb").glob("events.out.tfevents.*"))
    assert files
    tags, hparams = set(), {}
    for f in files:
        acc = ea.EventAccumulator(str(f), size_guidance={ea.SCALARS: 0, ea.TENSORS: 0})
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
        hparams.update(acc.PluginTagToContent("hparams"))
    for t in ("predictor/series_parallel_mse", "controller/tracking_mse",
              "population/series_parallel_mse_mean", "population/tracking_mse_max"):
        assert t in tags, (t, sorted(tags))
    exp = b"".join(v for k, v in hparams.items() if k.endswith("experiment"))
    assert b"population/tracking.mse.mean" in exp
