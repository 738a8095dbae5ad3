"""The controller's least-squares training: Levenberg-Marquardt on the H-step residuals,
the smoothness term and the actuator bound (trained through)."""
import copy
import dataclasses
import functools

import pytest
import torch
from torch.nn.utils import parameters_to_vector
from hydra import compose, initialize_config_dir

from _util import REPO
from mobile_nn.app import build_parts, run_config, validate
from mobile_nn.control import rollout, train_controller
from mobile_nn.lm import LevenbergMarquardt
from mobile_nn.members import Members
from mobile_nn.metrics import tracking_metrics
from mobile_nn.checkpoint import checkpoint_payload
from mobile_nn.models import MLPController, from_checkpoint
from mobile_nn.models.mlp import soft_bound
from mobile_nn.optim import StageConfig
from mobile_nn.pipeline import best_controllers, build_member, fit_controllers
from mobile_nn.trajectories import Lemniscate

F64 = torch.float64
LM = functools.partial(LevenbergMarquardt, damping=0.3, damping_min=0.3)
PAPER_BOUND = 0.0031  # the paper's tracking MSE


def _train(ctrl, robot, ref, q0, epochs, **kw):
    cfg = StageConfig(epochs=epochs, lr=1.0, optimizer=LM, updates_per_epoch=1, keep_best=True)
    return train_controller(Members([ctrl]), None, robot, ref.q_ext, q0, ref.n_steps, cfg, jacobian="plant",
                            progress=False, **kw)


def _metrics(ctrl, robot, ref, q0):
    with torch.no_grad():
        ro = rollout(ctrl, robot, ref.q_ext, q0[0] if q0.dim() > 1 else q0, ref.n_steps)
    return tracking_metrics(ref.q, ro.q, ro.u), ro


def _starts(n=4):
    q0 = torch.tensor(Lemniscate().start_pose(), dtype=F64)
    g = torch.Generator().manual_seed(0)
    return torch.cat((q0[None], q0 + torch.randn((n - 1, 3), generator=g, dtype=F64) * torch.tensor([0.1, 0.1, 0.3],
                                                                                                    dtype=F64)))


@pytest.fixture
def lap(robot):
    return Lemniscate().reference(100, robot.Ts, lookahead=8)


def test_least_squares_reaches_the_paper_bound_in_a_few_epochs(robot, scaling, lap):
    ctrl = MLPController(scaling, generator=torch.Generator().manual_seed(1))
    res = _train(ctrl, robot, lap, _starts(), epochs=12, horizon=3)
    m, _ = _metrics(ctrl, robot, lap, _starts())
    assert res.history[0][0] > 100 * PAPER_BOUND  # an untrained controller is far off
    assert m["mse"] < PAPER_BOUND, (m["mse"], res.history[0])


def test_smoothness_weight_gives_smoother_commands(robot, scaling, lap):
    out = {}
    for w in (0.0, 0.01):
        ctrl = MLPController(scaling, generator=torch.Generator().manual_seed(1))
        _train(ctrl, robot, lap, _starts(), epochs=10, horizon=3, smoothness_weight=w)
        out[w] = _metrics(ctrl, robot, lap, _starts())[0]
    assert out[0.01]["control_smoothness"] < out[0.0]["control_smoothness"], out
    assert out[0.01]["mse"] < PAPER_BOUND  # smoother, and still tracking


@pytest.mark.parametrize("optimizer, mode", [(LM, "batched"), (functools.partial(torch.optim.Adam), "batched"),
                                             (functools.partial(torch.optim.SGD), "per_pattern")],
                         ids=["lm", "adam", "sgd-per-pattern"])
def test_the_change_from_rest_is_not_penalised(robot, scaling, lap, optimizer, mode):
    """u(0) - u_prev(0) is no change of command (u_prev(0) is the rest input): with one
    step and a one-step loss the smoothness weight is the only difference, and changes nothing."""
    out = []
    for w in (0.0, 1e3):
        ctrl = MLPController(scaling, generator=torch.Generator().manual_seed(1))
        cfg = StageConfig(epochs=2, lr=1.0 if optimizer is LM else 1e-3, optimizer=optimizer, updates_per_epoch=1,
                          keep_best=False, mode=mode)
        train_controller(Members([ctrl]), None, robot, lap.q_ext, _starts(), 1, cfg, jacobian="plant",
                         progress=False, smoothness_weight=w)
        out.append(parameters_to_vector(ctrl.parameters()).detach())
    start = parameters_to_vector(MLPController(scaling, generator=torch.Generator().manual_seed(1)).parameters())
    assert not torch.equal(out[0], start)  # it trained
    torch.testing.assert_close(out[1], out[0], rtol=1e-12, atol=1e-12)


def test_v_max_bounds_the_commands_by_construction_and_trains_through(robot, scaling, lap):
    ctrl = MLPController(scaling, generator=torch.Generator().manual_seed(1), v_max=1.0)
    z = torch.randn(64, 8, dtype=F64) * 100  # far outside anything seen
    u = ctrl(z)
    assert u.abs().max() <= 1.0
    _train(ctrl, robot, lap, _starts(), epochs=10, horizon=3)
    m, ro = _metrics(ctrl, robot, lap, _starts())
    assert ro.u.abs().max() <= 1.0  # the lemniscate's feedforward needs up to 1.34 m/s
    assert m["mse"] < 0.1, m  # bounded, and still following (an untrained one drives off)
    # the bound is part of the model: it survives a checkpoint
    again = from_checkpoint(checkpoint_payload(ctrl))
    assert again.v_max == 1.0 and torch.equal(again(z), ctrl(z))


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "fast"])
def test_v_max_must_be_positive_and_finite(scaling, bad):
    with pytest.raises(ValueError, match="v_max"):
        MLPController(scaling, v_max=bad)


@pytest.mark.parametrize("knee", [0.0, 0.5, 0.9])
def test_soft_bound_passes_what_is_below_the_knee_and_never_reaches_the_bound(knee):
    u = torch.linspace(-20, 20, 40001, dtype=F64, requires_grad=True)
    b = soft_bound(u, 1.3, knee)
    inside = u.abs() <= knee * 1.3
    assert torch.equal(b[inside], u[inside])
    assert 1.3 - 1e-9 < b.abs().max() <= 1.3  # the bound holds, and is reached
    assert (b.diff() >= 0).all() and torch.equal(soft_bound(-u, 1.3, knee), -b)  # monotone, odd
    (g,) = torch.autograd.grad(b.sum(), u)
    # never steeper than 1, and at v_max itself still 1 - tanh(1)^2 = 0.42 whatever the knee: no dead zone near it
    assert (g >= 0).all() and g.max() <= 1.0 and (g[u.abs() <= 1.3] > 0.419).all()
    if knee == 0.0:  # the plain scaled tanh
        torch.testing.assert_close(b, 1.3 * torch.tanh(u / 1.3), rtol=0, atol=1e-15)
    else:
        k = torch.tensor(knee * 1.3 + 1e-7, dtype=F64, requires_grad=True)  # just past the knee
        (gk,) = torch.autograd.grad(soft_bound(k, 1.3, knee), k)
        assert abs(gk.item() - 1.0) < 1e-6


def test_the_knee_gives_a_bounded_controller_its_commands_on_a_feasible_reference(scaling):
    z = torch.randn(256, 8, dtype=F64)
    free = MLPController(scaling, generator=torch.Generator().manual_seed(1))(z)
    for knee in (0.0, 0.9):
        u = MLPController(scaling, generator=torch.Generator().manual_seed(1), v_max=1.0, bound_knee=knee)(z)
        small = free.abs() <= 0.9
        assert small.any() and u.abs().max() < 1.0
        assert torch.equal(u[small], free[small]) == (knee == 0.9)  # the tanh shrinks them all


@pytest.mark.parametrize("bad", [1.0, 1.5, -0.1, float("nan"), "soft"])
def test_bound_knee_must_lie_in_zero_one(scaling, bad):
    with pytest.raises(ValueError, match="controller.model.bound_knee"):
        MLPController(scaling, v_max=1.0, bound_knee=bad)


def test_a_checkpoint_from_before_the_knee_keeps_its_tanh(scaling):
    ctrl = MLPController(scaling, generator=torch.Generator().manual_seed(1), v_max=1.0, bound_knee=0.0)
    payload = checkpoint_payload(ctrl)
    del payload["metadata"]["bound_knee"]  # as saved before the option existed
    again, z = from_checkpoint(payload), torch.randn(64, 8, dtype=F64) * 3
    assert again.bound_knee == 0.0 and torch.equal(again(z), ctrl(z))
    assert from_checkpoint(checkpoint_payload(MLPController(scaling, v_max=1.0))).bound_knee == 0.9


def _params(c):
    return parameters_to_vector(c.parameters()).detach()


def test_q0_weight_k_is_the_first_robot_k_times(robot, scaling, lap):
    """The first robot weighted 3 is that robot three times: Levenberg-Marquardt's steps are
    invariant to the loss's scale, so the weights agree to rounding (and differ from weight 1)."""
    q0 = _starts(3)
    out = {}
    for name, starts, w in (("weighted", q0, 3.0), ("copies", torch.cat((q0[:1], q0[:1], q0)), 1.0),
                            ("plain", q0, 1.0)):
        ctrl = MLPController(scaling, generator=torch.Generator().manual_seed(1))
        _train(ctrl, robot, lap, starts, epochs=3, horizon=2, q0_weight=w)
        out[name] = _params(ctrl)
    assert float((out["weighted"] - out["copies"]).norm() / out["copies"].norm()) <= 1e-9
    assert float((out["weighted"] - out["plain"]).norm() / out["plain"].norm()) > 1e-3


def test_select_objective_scores_the_smoothness_too(robot, scaling, lap):
    """select=objective keeps the epoch of lowest MSE + w x excess change of command: its score
    lies above that epoch's MSE; with w = 0 it is select=mse, to the last bit."""
    res, ps = {}, {}
    for name, w, sel in (("objective", 0.01, "objective"), ("mse0", 0.0, "mse"), ("objective0", 0.0, "objective")):
        ctrl = MLPController(scaling, generator=torch.Generator().manual_seed(1))
        res[name] = _train(ctrl, robot, lap, _starts(), epochs=4, horizon=2, smoothness_weight=w, select=sel)
        ps[name] = _params(ctrl)
    r = res["objective"]
    assert r.best_mse[0] > r.history[0][r.best_epoch[0]]
    assert torch.equal(ps["objective0"], ps["mse0"])
    assert res["objective0"].best_mse == res["mse0"].best_mse


@pytest.mark.parametrize("kw, match", [(dict(smoothness_weight=-0.1), "smoothness_weight"),
                                       (dict(smoothness_weight=float("nan")), "smoothness_weight"),
                                       (dict(q0_weight=0.0), "q0_weight"), (dict(q0_weight=float("inf")), "q0_weight"),
                                       (dict(select="smooth"), "controller.select"),
                                       (dict(frame="literal"), "frame=exact")])
def test_least_squares_rejects_what_it_cannot_minimise(robot, scaling, lap, kw, match):
    with pytest.raises(ValueError, match=match):
        _train(MLPController(scaling), robot, lap, _starts(), epochs=1, **kw)


def test_a_population_takes_the_same_least_squares_steps_as_single_runs(robot, scaling, lap):
    """Per-member damping and accept/reject under vmap: each member's first epochs match its
    single run."""
    seeds, single = (3, 4), []
    for s in seeds:
        c = MLPController(scaling, generator=torch.Generator().manual_seed(s))
        _train(c, robot, lap, _starts(), epochs=3, horizon=2)
        single.append(c)
    pop = Members([MLPController(scaling, generator=torch.Generator().manual_seed(s)) for s in seeds], stacked=True)
    cfg = StageConfig(epochs=3, lr=1.0, optimizer=LM, updates_per_epoch=1, keep_best=True)
    q0 = _starts().expand(len(seeds), -1, -1)
    train_controller(pop, None, robot, lap.q_ext.expand(len(seeds), -1, -1), q0, lap.n_steps, cfg, jacobian="plant",
                     progress=False, horizon=2)
    for i, c in enumerate(single):
        a = torch.cat([v.detach().flatten() for v in pop.member(i).parameters()])
        b = torch.cat([v.detach().flatten() for v in c.parameters()])
        assert float((a - b).norm() / b.norm()) <= 1e-9, i


# ---------------------------------------------------------------- multi-start (controller.restarts)
def _restart_setup(*overrides):
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["experiment=smoke", "progress=false", *overrides])
    validate(cfg)
    return build_parts(cfg), run_config(cfg)


def _spoiled_candidates():
    """Three candidates whose first (the run's own draw) is spoiled, their start weights,
    and each trained alone for the restart epochs: (best MSE, trained copy) per candidate."""
    parts, rc = _restart_setup("controller.restarts=3", "controller.restart_epochs=2")
    m = build_member(parts, rc, 0)
    assert len(m.controllers) == 3
    with torch.no_grad():  # spoil the run's own draw: wheel speeds far beyond any reference
        m.controllers[0].Wb.fill_(-40.0)
    starts = copy.deepcopy(m.controllers)  # the restarts train the candidates in place
    stage = dataclasses.replace(rc.controller.stage, epochs=2, keep_best=True, stop_at_mse=None)
    alone = []
    for c in copy.deepcopy(starts):  # each candidate trained alone, as the restarts train it
        alone.append((fit_controllers(Members([c]), Members([m.predictors[0]]), parts.robot, [m], rc,
                                      stage).best_mse[0], c))
    return parts, rc, m, starts, alone


def test_restarts_keep_the_candidate_that_tracks_best():
    parts, rc, m, _, alone = _spoiled_candidates()
    rows = [{}]
    chosen, = best_controllers([m], Members([m.predictors[0]]), parts.robot, rc, rows)
    best = min(range(3), key=lambda j: alone[j][0])
    assert alone[0][0] > 10 * alone[best][0]  # the spoiled draw is far worse
    assert rows[0]["controller.restart_choice"] == best != 0
    assert rows[0]["controller.restart_mse"] == pytest.approx(alone[best][0], rel=1e-6)
    for k, v in alone[best][1].state_dict().items():  # it carries on from its trained weights
        assert torch.allclose(chosen.state_dict()[k], v, rtol=1e-6, atol=1e-9), k


def test_restarts_end_at_the_first_candidate_at_stop_at_mse():
    """With stop_at_mse the spoiled first draw is passed over, the first candidate at the
    target is kept, and the candidates after it are never trained."""
    parts, rc, m, starts, alone = _spoiled_candidates()
    mse = [v for v, _ in alone]
    stop = 1.001 * max(mse[1:])
    assert mse[0] > stop  # only the spoiled draw misses the target
    rc = dataclasses.replace(rc, controller=dataclasses.replace(
        rc.controller, stage=dataclasses.replace(rc.controller.stage, stop_at_mse=stop)))
    rows = [{}]
    best_controllers([m], Members([m.predictors[0]]), parts.robot, rc, rows)
    assert rows[0]["controller.restart_choice"] == 1 and rows[0]["controller.restart_mse"] <= stop
    for k, v in starts[2].state_dict().items():  # never trained
        assert torch.equal(m.controllers[2].state_dict()[k], v), k


def test_one_restart_is_the_run_without_restarts():
    parts, rc = _restart_setup("controller.restarts=1")
    parts4, rc4 = _restart_setup("controller.restarts=4")
    one, four = build_member(parts, rc, 3), build_member(parts4, rc4, 3)
    assert len(one.controllers) == 1 and len(four.controllers) == 4
    assert torch.equal(one.q0_train, four.q0_train)  # the extra draws come after the start poses
    for k, v in one.controllers[0].state_dict().items():
        assert torch.equal(four.controllers[0].state_dict()[k], v)
    assert not torch.equal(four.controllers[1].V, four.controllers[0].V)
