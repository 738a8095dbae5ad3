"""Identification and controller training: frozen predictor, progress, convergence, divergence."""
import math
import time

import pytest
import torch

from mobile_nn.control import closed_loop, train_controller
from mobile_nn.errors import Diverged
from mobile_nn.identification import predictor_mse, train_predictor
from mobile_nn.metrics import tracking_metrics
from mobile_nn.models import MLPController, ModifiedElman
from mobile_nn.optim import StageConfig
from mobile_nn.trajectories import Lemniscate

F64 = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.fixture
def trained_predictor(scaling, data):
    p = ModifiedElman(scaling, generator=_gen(0))
    train_predictor(p, data, StageConfig(epochs=3, lr=1.0, optimizer="lbfgs", updates_per_epoch=10),
                    parallel=False, stage="sp", progress=False)
    return p


@pytest.fixture
def short_ref():
    return Lemniscate().reference(20, 0.1)


def _q0():
    return torch.tensor(Lemniscate().start_pose(), dtype=F64)


@pytest.mark.parametrize("mode, opt, lr", [("batched", "adam", 0.03), ("per_pattern", "sgd", 0.05)])
def test_controller_training_leaves_predictor_bit_identical(robot, scaling, trained_predictor, short_ref,
                                                            mode, opt, lr):
    p = trained_predictor
    p.zero_grad(set_to_none=True)  # drop the identification's last gradients
    before = {k: v.clone() for k, v in p.state_dict().items()}
    ctrl = MLPController(scaling, generator=_gen(1))
    c_before = {k: v.clone() for k, v in ctrl.named_parameters()}
    res = train_controller(ctrl, p, robot, short_ref, _q0(),
                           StageConfig(epochs=4, lr=lr, optimizer=opt, mode=mode, keep_best=False,
                                       updates_per_epoch=2),
                           progress=False)
    assert len(res.history) == 4 and all(math.isfinite(v) for v in res.history)
    after = p.state_dict()
    assert before.keys() == after.keys()
    for k in before:
        assert torch.equal(before[k], after[k]), k
    # no gradient ever reached the predictor: the optimiser only holds controller params
    assert all(q.grad is None for q in p.parameters())
    # ... and the controller did move
    changed = [k for k, v in ctrl.named_parameters() if not torch.equal(v, c_before[k])]
    assert set(changed) == set(c_before), changed


def _sp_stage(mode, opt):
    if opt == "lbfgs":
        return StageConfig(epochs=5, lr=1.0, optimizer="lbfgs", mode=mode, keep_best=False, updates_per_epoch=10)
    if opt == "adam":
        return StageConfig(epochs=5, lr=0.01, optimizer="adam", mode=mode, keep_best=False)
    return StageConfig(epochs=5, lr=0.1, optimizer="sgd", mode=mode, keep_best=False)


@pytest.mark.parametrize("mode, opt", [("batched", "adam"), ("batched", "lbfgs"), ("per_pattern", "sgd")])
def test_series_parallel_training_reduces_mse(scaling, data, mode, opt):
    p = ModifiedElman(scaling, generator=_gen(0))
    mse0 = predictor_mse(p, data, parallel=False)
    log = []
    res = train_predictor(p, data, _sp_stage(mode, opt), parallel=False, stage="sp",
                          log=lambda tag, v, ep: log.append((tag, v, ep)), progress=False)
    mse1 = predictor_mse(p, data, parallel=False)
    assert len(res.history) == 5
    assert res.final_mse == pytest.approx(mse1, rel=1e-12)
    # keep_best is off: the reduction is the optimiser's own
    assert mse1 < 0.9 * mse0, (mse0, mse1, res.history)
    assert [e for _, _, e in log] == list(range(5))
    assert all(tag == "predictor/sp_mse" for tag, _, _ in log)


def test_parallel_training_reduces_parallel_mse(scaling, data, trained_predictor):
    p = trained_predictor
    mse0 = predictor_mse(p, data, parallel=True)
    train_predictor(p, data, StageConfig(epochs=10, lr=2e-3, optimizer="adam", keep_best=True),
                    parallel=True, stage="par", progress=False)
    assert predictor_mse(p, data, parallel=True) < mse0



def test_keep_best_history_is_mse_at_start_of_epoch(scaling, data):
    p = ModifiedElman(scaling, generator=_gen(0))
    mse0 = predictor_mse(p, data, parallel=False)
    res = train_predictor(p, data, StageConfig(epochs=3, lr=5.0, optimizer="sgd", keep_best=False),
                          parallel=False, stage="sp", progress=False)
    assert res.history[0] == pytest.approx(mse0, rel=1e-12)
    assert res.best_mse == min(res.history)


def test_predictor_keep_best_never_ends_worse_than_start(scaling, data):
    # plain SGD with a large step: epoch 0 (the initial weights) is the best one
    p = ModifiedElman(scaling, generator=_gen(0))
    mse0 = predictor_mse(p, data, parallel=False)
    res = train_predictor(p, data, StageConfig(epochs=3, lr=5.0, optimizer="sgd", keep_best=True),
                          parallel=False, stage="sp", progress=False)
    assert res.best_epoch == 0 and res.best_mse == pytest.approx(mse0, rel=1e-12)
    assert res.final_mse == pytest.approx(predictor_mse(p, data, parallel=False), rel=1e-12)
    assert res.final_mse <= mse0 * (1 + 1e-12)


def test_controller_keep_best_restores_the_best_epoch(robot, scaling, short_ref):
    ctrl = MLPController(scaling, generator=_gen(0))
    res = train_controller(ctrl, None, robot, short_ref, _q0(),
                           StageConfig(epochs=4, lr=0.3, optimizer="sgd", keep_best=True), jacobian="plant",
                           progress=False)
    ro = closed_loop(ctrl, robot, short_ref, _q0())
    restored = tracking_metrics(short_ref.q, ro.q, ro.u)["mse"]
    # the closed loop is deterministic: the restored weights must give exactly best_mse
    assert restored == pytest.approx(res.best_mse, rel=1e-9)


def test_plant_jacobian_controller_tracks_lemniscate(robot, scaling):
    ref = Lemniscate().reference(100, robot.Ts)  # one lap
    q0 = _q0()
    ctrl = MLPController(scaling, generator=_gen(1))
    cfg = StageConfig(epochs=150, lr=0.03, optimizer="adam", schedule="cosine", lr_final=0.02,
                      updates_per_epoch=10, keep_best=True)
    t = time.perf_counter()
    res = train_controller(ctrl, None, robot, ref, q0, cfg, jacobian="plant", progress=False)
    elapsed = time.perf_counter() - t
    ro = closed_loop(ctrl, robot, ref, q0)
    m = tracking_metrics(ref.q, ro.q, ro.u)
    assert m["mse"] < 0.01, (m, res.best_mse, res.best_epoch)
    assert res.history[0] > 10 * m["mse"]  # it learned (an untrained controller is far off)
    assert elapsed < 60, elapsed


def test_train_controller_rejects_bad_arguments(robot, scaling, short_ref):
    ctrl = MLPController(scaling, generator=_gen(1))
    cfg = StageConfig(epochs=1)
    with pytest.raises(ValueError, match="frame"):
        train_controller(ctrl, None, robot, short_ref, _q0(), cfg, frame="nope", jacobian="plant", progress=False)
    with pytest.raises(ValueError, match="jacobian"):
        train_controller(ctrl, None, robot, short_ref, _q0(), cfg, jacobian="nope", progress=False)
    with pytest.raises(ValueError, match="predictor"):
        train_controller(ctrl, None, robot, short_ref, _q0(), cfg, jacobian="predictor", progress=False)


# ---------------------------------------------------------------- divergence
ABSURD = dict(epochs=100, lr=1e6, optimizer="sgd", keep_best=False)


@pytest.mark.parametrize("mode", ["batched", "per_pattern"])
def test_predictor_training_raises_diverged(scaling, data, mode):
    p = ModifiedElman(scaling, generator=_gen(0))
    log = []
    with pytest.raises(Diverged) as ei:
        train_predictor(p, data, StageConfig(mode=mode, **ABSURD), parallel=False, stage="sp",
                        log=lambda tag, v, ep: log.append(v), progress=False)
    assert ei.value.stage == "sp"
    assert "sp" in str(ei.value)
    assert all(math.isfinite(v) for v in log)  # nothing non-finite was ever reported


@pytest.mark.parametrize("mode", ["batched", "per_pattern"])
def test_plant_controller_training_raises_diverged(robot, scaling, short_ref, mode):
    ctrl = MLPController(scaling, generator=_gen(0))
    log = []
    with pytest.raises(Diverged) as ei:
        train_controller(ctrl, None, robot, short_ref, _q0(), StageConfig(mode=mode, **ABSURD), jacobian="plant",
                         log=lambda tag, v, ep: log.append(v), progress=False)
    assert ei.value.stage == "controller"
    assert all(math.isfinite(v) for v in log)


@pytest.mark.parametrize("mode", ["batched", "per_pattern"])
def test_predictor_controller_training_never_yields_nan(robot, scaling, trained_predictor, short_ref, mode):
    # through a saturating predictor an absurd step may just stall the controller (the
    # predictor's u-Jacobian vanishes); either way it must be Diverged or finite, never NaNs
    ctrl = MLPController(scaling, generator=_gen(0))
    try:
        res = train_controller(ctrl, trained_predictor, robot, short_ref, _q0(),
                               StageConfig(mode=mode, **ABSURD), progress=False)
    except Diverged as e:
        assert e.stage == "controller"
        return
    assert len(res.history) == ABSURD["epochs"]
    assert all(math.isfinite(v) for v in res.history + res.model_history)
    assert all(torch.isfinite(v).all() for v in ctrl.parameters())
    ro = closed_loop(ctrl, robot, short_ref, _q0())
    assert torch.isfinite(ro.q).all() and torch.isfinite(ro.u).all()


@pytest.mark.parametrize("kw", [dict(epochs=-1), dict(epochs=1.5), dict(lr=0.0), dict(lr=-1.0),
                                dict(lr=float("nan")), dict(optimizer="rmsprop"), dict(mode="nope"),
                                dict(schedule="nope"), dict(lr_final=0.0), dict(updates_per_epoch=0)])
def test_stage_config_validation(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        StageConfig(**kw)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_scripted_lbfgs_stage_equals_the_closure_stage(scaling, data, dtype, monkeypatch):
    # the default identification path (a whole L-BFGS step in TorchScript) against the
    # closure path it replaces: the same history and weights, bit for bit
    import mobile_nn.identification as ident

    cfg = StageConfig(epochs=4, lr=1.0, optimizer="lbfgs", updates_per_epoch=20)
    from mobile_nn.signals import ExcitationData

    d = ExcitationData(data.u.to(dtype), data.q.to(dtype), data.trials)
    out = []
    for scripted in (True, False):
        monkeypatch.setattr(ident, "SCRIPTED_LBFGS", scripted)
        p = ModifiedElman(scaling, generator=_gen(0), dtype=dtype)
        res = train_predictor(p, d, cfg, parallel=False, stage="sp", progress=False)
        out.append((res.history, res.final_mse, [w.clone() for w in p.parameters()]))
    assert out[0][0] == out[1][0] and out[0][1] == out[1][1]
    assert all(torch.equal(a, b) for a, b in zip(out[0][2], out[1][2]))


@pytest.mark.parametrize("robots", [(4,), (), (2, 3)])
def test_written_controller_chunks_equal_autograd(robot, scaling, trained_predictor, monkeypatch, robots):
    # the default pair's training chunks (forward and autograd's backward written out in
    # TorchScript) against autograd itself: the same history and weights, bit for bit, for
    # a batch of start poses, one robot, and a 2-D batch
    import mobile_nn.control as control

    ref = Lemniscate().reference(40, 0.1, lookahead=8)
    q0 = _q0() + 0.05 * torch.randn(robots + (3,), generator=_gen(3), dtype=F64)
    cfg = StageConfig(epochs=6, lr=0.015, optimizer="adam", updates_per_epoch=4, keep_best=False)
    assert control._written_chunk(MLPController(scaling), trained_predictor, "exact", "predictor", 1)
    assert not control._written_chunk(MLPController(scaling), trained_predictor, "literal", "predictor", 1)
    assert not control._written_chunk(MLPController(scaling), trained_predictor, "exact", "predictor", 2)
    out = []
    for written in (True, False):
        monkeypatch.setattr(control, "WRITTEN_CHUNKS", written)
        ctrl = MLPController(scaling, generator=_gen(1))
        res = train_controller(ctrl, trained_predictor, robot, ref, q0, cfg, progress=False)
        out.append((res.history, res.model_history, [w.detach().clone() for w in ctrl.parameters()]))
    assert out[0][0] == out[1][0] and out[0][1] == out[1][1]
    assert all(torch.equal(a, b) for a, b in zip(out[0][2], out[1][2]))
