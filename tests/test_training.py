"""Identification and controller training: frozen predictor, progress, convergence, divergence."""
import functools
import math
import time

import pytest
import torch

from mobile_nn.control import rollout, train_controller
from mobile_nn.errors import Diverged
from mobile_nn.identification import pose_sq_error, predictor_mse, train_predictor
from mobile_nn.lm import LevenbergMarquardt
from mobile_nn.members import Members
from mobile_nn.metrics import tracking_metrics
from mobile_nn.models import MLPController, ModifiedElman
from mobile_nn.optim import StageConfig
from mobile_nn.signals import ExcitationData
from mobile_nn.trajectories import Lemniscate

F64 = torch.float64
Adam, SGD = torch.optim.Adam, torch.optim.SGD


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _mse(p, data, parallel):
    """predictor_mse of one model, as a float."""
    return float(predictor_mse(Members([p]), data, parallel=parallel))


def _train_p(p, data, cfg, parallel=False, **kw):
    return train_predictor(Members([p]), data, cfg, parallel=parallel, stage=kw.pop("stage", "sp"),
                           progress=False, **kw)


def _train_c(ctrl, pred, robot, ref, q0, cfg, **kw):
    return train_controller(Members([ctrl]), None if pred is None else Members([pred]), robot, ref.q_ext, q0,
                            ref.n_steps, cfg, progress=False, **kw)


def _loop(ctrl, robot, ref, q0):
    with torch.no_grad():
        return rollout(ctrl, robot, ref.q_ext, q0, ref.n_steps)


@pytest.fixture
def trained_predictor(scaling, data):
    p = ModifiedElman(scaling, generator=_gen(0))
    _train_p(p, data, StageConfig(epochs=3, lr=1.0, optimizer=LevenbergMarquardt, updates_per_epoch=10))
    return p


@pytest.fixture
def short_ref():
    return Lemniscate().reference(20, 0.1)


def _q0():
    return torch.tensor(Lemniscate().start_pose(), dtype=F64)


@pytest.mark.parametrize("mode, opt, lr", [
    ("batched", Adam, 0.03), ("per_pattern", SGD, 0.05),
    # the chunk updates step with a closure, so a line-search optimiser trains the controller too
    ("batched", functools.partial(torch.optim.LBFGS, max_iter=3, line_search_fn="strong_wolfe"), 0.5),
    # least squares through the frozen predictor (the default): it is passed in, never updated
    ("batched", functools.partial(LevenbergMarquardt, damping=0.3, damping_min=0.3), 1.0)])
def test_controller_training_leaves_predictor_bit_identical(robot, scaling, trained_predictor, short_ref,
                                                            mode, opt, lr):
    p = trained_predictor
    p.zero_grad(set_to_none=True)  # drop the identification's last gradients
    before = {k: v.clone() for k, v in p.state_dict().items()}
    ctrl = MLPController(scaling, generator=_gen(1))
    c_before = {k: v.clone() for k, v in ctrl.named_parameters()}
    res = _train_c(ctrl, p, robot, short_ref, _q0(),
                   StageConfig(epochs=4, lr=lr, optimizer=opt, mode=mode, keep_best=False, updates_per_epoch=2))
    assert len(res.history) == 1 and len(res.history[0]) == 4 and all(math.isfinite(v) for v in res.history[0])
    after = p.state_dict()
    assert before.keys() == after.keys()
    for k in before:
        assert torch.equal(before[k], after[k]), k
    # no gradient ever reached the predictor: the optimiser only holds controller params
    assert all(q.grad is None for q in p.parameters())
    # ... and the controller did move
    changed = [k for k, v in ctrl.named_parameters() if not torch.equal(v, c_before[k])]
    assert set(changed) == set(c_before), changed


SP_STAGES = {
    "adam": StageConfig(epochs=5, lr=0.01, optimizer=Adam, keep_best=False),
    # what {_target_: torch.optim.LBFGS, _partial_: true, max_iter: 10, ...} builds (single runs only)
    "lbfgs": StageConfig(epochs=5, lr=1.0, keep_best=False, optimizer=functools.partial(
        torch.optim.LBFGS, max_iter=10, history_size=20, line_search_fn="strong_wolfe")),
    "lm": StageConfig(epochs=5, lr=1.0, optimizer=LevenbergMarquardt, keep_best=False, updates_per_epoch=5),
    "sgd-per-pattern": StageConfig(epochs=5, lr=0.1, optimizer=SGD, mode="per_pattern", keep_best=False),
}


@pytest.mark.parametrize("name", list(SP_STAGES))
def test_series_parallel_training_reduces_mse(scaling, data, name):
    p = ModifiedElman(scaling, generator=_gen(0))
    mse0 = _mse(p, data, parallel=False)
    log = []
    res = _train_p(p, data, SP_STAGES[name], log=lambda tag, v, ep: log.append((tag, v, ep)))
    mse1 = _mse(p, data, parallel=False)
    assert len(res.history[0]) == 5
    assert res.final_mse[0] == pytest.approx(mse1, rel=1e-12)
    # keep_best is off: the reduction is the optimiser's own
    assert mse1 < 0.9 * mse0, (mse0, mse1, res.history)
    assert [e for _, _, e in log] == list(range(5))
    assert all(tag == "predictor/sp_mse" and len(v) == 1 for tag, v, _ in log)  # one value per member


@pytest.mark.parametrize("units", ["physical", "network"])
def test_physical_error_units_descend_the_reported_free_run_mse(scaling, data, trained_predictor, units):
    """error_units=physical: the full-gradient step descends 0.5 x the reported free-run MSE
    (m^2 + rad^2) itself; network units weigh the heading otherwise, so their step differs."""
    p = trained_predictor
    start = {k: v.detach().clone() for k, v in p.named_parameters()}
    pred, _ = p.record_states(data.u, data.q, q0=data.q[..., 0, :], parallel=True)
    grads = torch.autograd.grad(0.5 * pose_sq_error(data.q[..., 1:, :], pred).mean(), list(p.parameters()))
    lr = 1e-3
    _train_p(p, data, StageConfig(epochs=1, lr=lr, optimizer=SGD, gradient="full", error_units=units,
                                  keep_best=False), parallel=True, stage="par")
    step = {k: v.detach() - start[k] for k, v in p.named_parameters()}
    same = all(float((step[k] + lr * g).abs().max()) <= 1e-9 * float(g.abs().max()) * lr for k, g in zip(start, grads))
    assert same == (units == "physical")


def test_parallel_training_reduces_parallel_mse(scaling, data, trained_predictor):
    p = trained_predictor
    mse0 = _mse(p, data, parallel=True)
    _train_p(p, data, StageConfig(epochs=10, lr=2e-3, optimizer=Adam, keep_best=True), parallel=True, stage="par")
    assert _mse(p, data, parallel=True) < mse0


def test_stages_train_in_float32(scaling, data):
    d = ExcitationData(data.u.float(), data.q.float(), data.trials)
    p = ModifiedElman(scaling, generator=_gen(0), dtype=torch.float32)
    mse0 = _mse(p, d, parallel=False)
    res = _train_p(p, d, SP_STAGES["lm"])
    assert all(w.dtype == torch.float32 for w in p.state_dict().values())
    assert _mse(p, d, parallel=False) < 0.9 * mse0, res.history


def test_keep_best_history_is_mse_at_start_of_epoch(scaling, data):
    p = ModifiedElman(scaling, generator=_gen(0))
    mse0 = _mse(p, data, parallel=False)
    res = _train_p(p, data, StageConfig(epochs=3, lr=5.0, optimizer=SGD, keep_best=False))
    assert res.history[0][0] == pytest.approx(mse0, rel=1e-12)
    assert res.best_mse[0] == min(res.history[0])


def test_predictor_keep_best_never_ends_worse_than_start(scaling, data):
    # plain SGD with a large step: epoch 0 (the initial weights) is the best one
    p = ModifiedElman(scaling, generator=_gen(0))
    mse0 = _mse(p, data, parallel=False)
    res = _train_p(p, data, StageConfig(epochs=3, lr=5.0, optimizer=SGD, keep_best=True))
    assert res.best_epoch == [0] and res.best_mse[0] == pytest.approx(mse0, rel=1e-12)
    assert res.final_mse[0] == pytest.approx(_mse(p, data, parallel=False), rel=1e-12)
    assert res.final_mse[0] <= mse0 * (1 + 1e-12)


def test_patience_ends_a_stage_that_stops_improving(scaling, data):
    # plain SGD with a large step: epoch 0 stays the best, so 3 more epochs end the stage
    p = ModifiedElman(scaling, generator=_gen(0))
    w0 = {k: v.clone() for k, v in p.state_dict().items()}
    res = _train_p(p, data, StageConfig(epochs=20, lr=5.0, optimizer=SGD, keep_best=True, patience=3))
    assert len(res.history[0]) == 4 and res.best_epoch == [0]
    assert all(torch.equal(v, w0[k]) for k, v in p.state_dict().items())


def test_patience_stops_each_population_member_where_its_single_run_ends(scaling, data):
    """Members stop at different epochs; each ends as its own single run does."""
    cfg = StageConfig(epochs=30, lr=0.05, optimizer=Adam, keep_best=False, patience=2)
    singles = [ModifiedElman(scaling, generator=_gen(s)) for s in range(4)]
    pop = Members([ModifiedElman(scaling, generator=_gen(s)) for s in range(4)])
    res_pop = train_predictor(pop, ExcitationData(*(x.expand(4, *x.shape) for x in (data.u, data.q)), data.trials),
                              cfg, parallel=False, stage="sp", progress=False)
    runs = [_train_p(p, data, cfg) for p in singles]
    assert len({len(r.history[0]) for r in runs}) > 1  # the members really stop apart
    for i, (p, r) in enumerate(zip(singles, runs)):
        assert len(res_pop.history[i]) == len(r.history[0])
        torch.testing.assert_close(torch.tensor(res_pop.history[i]), torch.tensor(r.history[0]), rtol=1e-9, atol=0)
        for k, v in p.state_dict().items():
            torch.testing.assert_close(pop.member(i).state_dict()[k], v, rtol=1e-9, atol=1e-12)


def test_controller_keep_best_restores_the_best_epoch(robot, scaling, short_ref):
    ctrl = MLPController(scaling, generator=_gen(0))
    res = _train_c(ctrl, None, robot, short_ref, _q0(), StageConfig(epochs=4, lr=0.3, optimizer=SGD, keep_best=True),
                   jacobian="plant")
    ro = _loop(ctrl, robot, short_ref, _q0())
    restored = tracking_metrics(short_ref.q, ro.q, ro.u)["mse"]
    # the closed loop is deterministic: the restored weights must give exactly best_mse
    assert restored == pytest.approx(res.best_mse[0], rel=1e-9)


def test_plant_jacobian_controller_tracks_lemniscate(robot, scaling):
    ref = Lemniscate().reference(100, robot.Ts)  # one lap
    q0 = _q0()
    ctrl = MLPController(scaling, generator=_gen(1))
    cfg = StageConfig(epochs=150, lr=0.03, optimizer=Adam, schedule="cosine", lr_final=0.02,
                      updates_per_epoch=10, keep_best=True)
    t = time.perf_counter()
    res = _train_c(ctrl, None, robot, ref, q0, cfg, jacobian="plant")
    elapsed = time.perf_counter() - t
    ro = _loop(ctrl, robot, ref, q0)
    m = tracking_metrics(ref.q, ro.q, ro.u)
    assert m["mse"] < 0.01, (m, res.best_mse, res.best_epoch)
    assert res.history[0][0] > 10 * m["mse"]  # it learned (an untrained controller is far off)
    assert elapsed < 60, elapsed


@pytest.mark.parametrize("robots", [(), (3,)])
def test_rollout_records_what_the_controller_and_the_predictor_saw(robot, scaling, trained_predictor, robots):
    ref = Lemniscate().reference(15, 0.1, lookahead=8)
    q0 = _q0() + 0.05 * torch.randn(robots + (3,), generator=_gen(2), dtype=F64)
    ctrl = MLPController(scaling, generator=_gen(1))
    with torch.no_grad():
        ro = rollout(ctrl, robot, ref.q_ext, q0, ref.n_steps, predictor=trained_predictor)
        plain = rollout(ctrl, robot, ref.q_ext, q0, ref.n_steps)
        # the predictor beside the robot runs series-parallel on the visited poses
        q_m, (q_in, *states) = trained_predictor.record_states(ro.u, ro.q)
    assert ro.q.shape == robots + (16, 3) and ro.u.shape == ro.u_prev.shape == robots + (15, 2)
    assert torch.equal(ro.q, plain.q) and torch.equal(ro.u, plain.u)  # it only watches
    assert plain.q_m is None and plain.states == ()
    assert torch.equal(ro.q[..., 0, :], q0)
    assert torch.equal(ro.u_prev[..., 0, :], torch.zeros_like(ro.u[..., 0, :]))  # at rest before k = 0
    assert torch.equal(ro.u_prev[..., 1:, :], ro.u[..., :-1, :])
    assert torch.allclose(ro.q[..., 1:, :], robot.rollout(q0, ro.u)[..., 1:, :], rtol=0, atol=1e-12)
    assert torch.allclose(ro.q_m, q_m, rtol=0, atol=1e-12)
    assert len(ro.states) == len(states) == 2
    assert all(torch.allclose(a, b, rtol=0, atol=1e-12) for a, b in zip(ro.states, states))
    # autograd records it or not as the caller's context says
    assert rollout(ctrl, robot, ref.q_ext, q0, 3).u.requires_grad


@pytest.mark.parametrize("robots", [(4,), (), (2, 3)])
def test_a_batch_of_start_poses_trains_and_monitors_the_first_robot(robot, scaling, trained_predictor, robots):
    # every robot's steps enter the loss; the monitored MSE is the closed-loop tracking MSE
    # of the first robot (for one robot, a batch of them, and a 2-D batch)
    ref = Lemniscate().reference(40, 0.1, lookahead=8)
    q0 = _q0() + 0.05 * torch.randn(robots + (3,), generator=_gen(3), dtype=F64)
    first = q0.reshape(-1, 3)[0]
    ctrl = MLPController(scaling, generator=_gen(1))
    ro = _loop(ctrl, robot, ref, first)
    mse0 = tracking_metrics(ref.q, ro.q, ro.u)["mse"]
    cfg = StageConfig(epochs=6, lr=0.015, optimizer=Adam, updates_per_epoch=4, keep_best=False)
    res = _train_c(ctrl, trained_predictor, robot, ref, q0, cfg)
    assert res.history[0][0] == pytest.approx(mse0, rel=1e-12)  # the initial weights, first robot
    assert len(res.history[0]) == len(res.model_history[0]) == 6
    assert all(math.isfinite(v) for v in res.history[0] + res.model_history[0])


def test_train_controller_rejects_bad_arguments(robot, scaling, short_ref):
    ctrl = MLPController(scaling, generator=_gen(1))
    cfg = StageConfig(epochs=1)
    with pytest.raises(ValueError, match="frame"):
        _train_c(ctrl, None, robot, short_ref, _q0(), cfg, frame="nope", jacobian="plant")
    with pytest.raises(ValueError, match="jacobian"):
        _train_c(ctrl, None, robot, short_ref, _q0(), cfg, jacobian="nope")
    with pytest.raises(ValueError, match="predictor"):
        _train_c(ctrl, None, robot, short_ref, _q0(), cfg, jacobian="predictor")


def test_lbfgs_is_refused_for_a_population(scaling, data):
    # torch.optim.LBFGS runs one line search over all the tensors it holds: it would couple
    # the members of a population
    pop = Members([ModifiedElman(scaling, generator=_gen(s)) for s in range(2)])
    d = ExcitationData(torch.stack([data.u, data.u]), torch.stack([data.q, data.q]), data.trials)
    with pytest.raises(ValueError, match="LBFGS"):
        train_predictor(pop, d, SP_STAGES["lbfgs"], parallel=False, stage="sp", progress=False)


# ---------------------------------------------------------------- divergence
ABSURD = dict(epochs=100, lr=1e6, optimizer=SGD, keep_best=False)


@pytest.mark.parametrize("mode", ["batched", "per_pattern"])
def test_predictor_training_raises_diverged(scaling, data, mode):
    p = ModifiedElman(scaling, generator=_gen(0))
    log = []
    with pytest.raises(Diverged) as ei:
        _train_p(p, data, StageConfig(mode=mode, **ABSURD), log=lambda tag, v, ep: log.extend(v))
    assert ei.value.stage == "sp"
    assert "sp" in str(ei.value)
    assert all(math.isfinite(v) for v in log)  # nothing non-finite was ever reported


@pytest.mark.parametrize("mode", ["batched", "per_pattern"])
def test_plant_controller_training_raises_diverged(robot, scaling, short_ref, mode):
    ctrl = MLPController(scaling, generator=_gen(0))
    log = []
    with pytest.raises(Diverged) as ei:
        _train_c(ctrl, None, robot, short_ref, _q0(), StageConfig(mode=mode, **ABSURD), jacobian="plant",
                 log=lambda tag, v, ep: log.extend(v))
    assert ei.value.stage == "controller"
    assert all(math.isfinite(v) for v in log)


@pytest.mark.parametrize("mode", ["batched", "per_pattern"])
def test_predictor_controller_training_never_yields_nan(robot, scaling, trained_predictor, short_ref, mode):
    # through a saturating predictor an absurd step may just stall the controller (the
    # predictor's u-Jacobian vanishes); either way it must be Diverged or finite, never NaNs
    ctrl = MLPController(scaling, generator=_gen(0))
    try:
        res = _train_c(ctrl, trained_predictor, robot, short_ref, _q0(), StageConfig(mode=mode, **ABSURD))
    except Diverged as e:
        assert e.stage == "controller"
        return
    assert len(res.history[0]) == ABSURD["epochs"]
    assert all(math.isfinite(v) for v in res.history[0] + res.model_history[0])
    assert all(torch.isfinite(v).all() for v in ctrl.parameters())
    ro = _loop(ctrl, robot, short_ref, _q0())
    assert torch.isfinite(ro.q).all() and torch.isfinite(ro.u).all()


@pytest.mark.parametrize("kw", [dict(epochs=-1), dict(epochs=1.5), dict(lr=0.0), dict(lr=-1.0),
                                dict(lr=float("nan")), dict(optimizer="rmsprop"), dict(mode="nope"),
                                dict(schedule="nope"), dict(lr_final=0.0), dict(updates_per_epoch=0),
                                dict(patience=0), dict(patience=2.5)])
def test_stage_config_validation(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        StageConfig(**kw)
