"""Classical baselines: the Kanayama law and CasADi NMPC on the paper's lemniscate.

Numbers measured on the paper's setting (L = 0.306 m, Ts = 0.1 s, lemniscate, start pose
q(0) = [0.75, -0.1, pi/2], one period = 100 samples), tracking MSE of
mobile_nn.metrics.tracking_metrics (reproduce with ``python benchmarks/baselines_report.py``):

    feedforward only (all gains 0)   2.358e-1
    Kanayama, default gains          1.345e-4
    NMPC H=8, unbounded              9.420e-5
    Kanayama, v_max = 0.8            9.849e-1   (the reference needs up to 1.345 m/s)
    NMPC H=8, v_max = 0.8            1.337e-1   (H=5: 1.646e-1, H=10: 1.177e-1)

Everything is deterministic float64 arithmetic (the NMPC up to solver tolerance), so the
thresholds below sit 1.5x above the measured values: loose enough for another BLAS or
CasADi build, tight enough that a wrong sign, index or unit fails.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from mobile_nn.baselines import NMPC, Kanayama, _feedforward, _lemniscate_setup, _run
from mobile_nn.robot import Unicycle, robot_frame_error

CONF = Path(__file__).resolve().parents[1] / "conf" / "controller"

KANAYAMA_MSE = 1.345e-4      # measured, default gains
FEEDFORWARD_MSE = 2.358e-1   # measured, gains 0 (the do-nothing controller)


@pytest.fixture(scope="module")
def lemniscate():
    return _lemniscate_setup(100)


def _mse(tracker, lemniscate, q0=None):
    plant, ref, q_start = lemniscate
    ep, m = _run(tracker, plant, ref, q_start if q0 is None else q0)
    return m["mse"], ep


# ------------------------------------------------------------------------------ Kanayama
def test_kanayama_tracks_the_lemniscate(lemniscate):
    mse, ep = _mse(Kanayama(), lemniscate)
    ff, _ = _mse(Kanayama(K_x=0.0, K_theta=0.0), lemniscate)
    assert ff == pytest.approx(FEEDFORWARD_MSE, rel=1e-3)
    assert mse < 1.5 * KANAYAMA_MSE, mse
    assert mse < ff / 1000, (mse, ff)        # three orders of magnitude better than no feedback
    # the error has died out by the end of the period (the MSE is the start-up transient)
    plant, ref, _ = lemniscate
    e_end = (torch.as_tensor(ep.q_ref[-10:]) - torch.as_tensor(ep.q[-10:]))[:, :2].norm(dim=-1)
    assert float(e_end.max()) < 2e-3


def test_kanayama_current_target_beats_next(lemniscate):
    """The documented choice: q_r(k) (consistent with the forward-difference feedforward)
    against q_r(k+1), each at its own best gains of the tuning grid."""
    cur, _ = _mse(Kanayama(target="current"), lemniscate)
    nxt, _ = _mse(Kanayama(K_x=0.5, K_theta=3.0, target="next"), lemniscate)
    assert cur < nxt / 50, (cur, nxt)


def test_kanayama_zero_error_stays_zero(lemniscate):
    """Started exactly on the forward-difference reference, the feedforward alone reproduces
    it; the feedback must not disturb that."""
    plant, ref, _ = lemniscate
    _, ep = _mse(Kanayama(), lemniscate, q0=ref.q[0].clone())
    e = robot_frame_error(torch.as_tensor(ep.q_ref), torch.as_tensor(ep.q))
    assert float(e.abs().max()) < 1e-10


def test_kanayama_default_is_critically_damped():
    k = Kanayama()
    assert k.K_y == k.K_theta ** 2 / 4
    k = Kanayama(K_theta=3.0)
    assert k.K_y == 2.25
    assert Kanayama(K_theta=3.0, K_y=1.0).K_y == 1.0


@pytest.mark.parametrize("key", ["K_x", "K_theta", "K_y", "L", "v_max"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_kanayama_rejects_non_finite_parameters(key, bad):
    with pytest.raises(ValueError, match=f"controller.tracker.{key}"):
        Kanayama(**{key: bad})


@pytest.mark.parametrize("kw", [dict(K_x=-1.0), dict(K_theta=-0.1), dict(v_max=0.0), dict(L=0.0),
                                dict(K_x="1"), dict(target="k+1")])
def test_kanayama_rejects_out_of_range(kw):
    with pytest.raises(ValueError, match="controller.tracker."):
        Kanayama(**kw)


def test_kanayama_batched_equals_one_by_one(lemniscate):
    plant, ref, q0 = lemniscate
    g = torch.Generator().manual_seed(0)
    qb = q0 + torch.randn((2, 3, 3), generator=g, dtype=q0.dtype) * torch.tensor([0.1, 0.1, 0.3])
    k = Kanayama(v_max=1.2)
    ub = k.act(7, qb, ref)
    assert ub.shape == (2, 3, 2)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(ub[i, j], k.act(7, qb[i, j], ref), rtol=0, atol=1e-15)


def test_kanayama_batched_references(lemniscate):
    """A batch of references (B, M, 3) pairs reference b with robot b."""
    from mobile_nn.trajectories import Reference

    plant, ref, q0 = lemniscate
    refb = Reference(t=ref.t, q_ext=torch.stack([ref.q_ext, ref.q_ext + 0.1]),
                     v=torch.stack([ref.v, ref.v]), omega=torch.stack([ref.omega, ref.omega]),
                     Ts=ref.Ts, period_steps=ref.period_steps)
    k = Kanayama()
    qb = torch.stack([q0, q0])
    ub = k.act(3, qb, refb)
    torch.testing.assert_close(ub[0], k.act(3, q0, ref))
    assert not torch.allclose(ub[0], ub[1])


def test_kanayama_v_max_scales_the_command(lemniscate):
    plant, ref, q0 = lemniscate
    _, ep = _mse(Kanayama(v_max=0.8), lemniscate)
    assert abs(ep.u).max() <= 0.8 + 1e-12
    # scaling keeps the ratio V_R / V_L of the unbounded law
    k, kb = Kanayama(), Kanayama(v_max=0.8)
    u, ub = k.act(0, q0, ref), kb.act(0, q0, ref)
    assert float(u.abs().max()) > 0.8
    torch.testing.assert_close(ub, u * 0.8 / u.abs().max())


def test_kanayama_yaml_matches_the_defaults():
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    # the controller yamls interpolate ${robot.L} / ${robot.Ts}: resolve them beside the robot config
    root = OmegaConf.merge({"robot": OmegaConf.load(CONF.parent / "robot" / "unicycle.yaml")},
                           {"controller": OmegaConf.load(CONF / "kanayama.yaml")})
    cfg = root.controller
    assert cfg.kind == "kanayama"
    k = instantiate(cfg.tracker)
    d = Kanayama()
    assert isinstance(k, Kanayama)
    assert (k.K_x, k.K_theta, k.K_y, k.L, k.v_max, k.target) == \
        (d.K_x, d.K_theta, d.K_y, d.L, d.v_max, d.target)


# ---------------------------------------------------------------------------------- NMPC
# Skipped, not failed, where CasADi is not installed (it is not a core dependency); the
# Kanayama tests above and the NMPC argument checks (which run before CasADi is imported)
# run either way.
def _has_casadi() -> bool:
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


pytestmark_nmpc = pytest.mark.skipif(not _has_casadi(), reason="the NMPC baseline needs casadi==3.8.2")

NMPC_MSE_H = {5: 1.025e-4, 8: 9.420e-5, 10: 9.303e-5}  # measured, unbounded
NMPC_MSE_VMAX = {5: 1.646e-1, 10: 1.177e-1}  # measured, v_max = 0.8
KANAYAMA_MSE_VMAX = 9.849e-1  # measured, default gains, v_max = 0.8


@pytestmark_nmpc
@pytest.mark.parametrize("horizon", [5, 8, 10])
def test_nmpc_beats_kanayama_on_the_lemniscate(lemniscate, horizon):
    nm = NMPC(horizon=horizon)
    mse, ep = _mse(nm, lemniscate)
    kan, _ = _mse(Kanayama(), lemniscate)
    assert mse < 1.5 * NMPC_MSE_H[horizon], mse
    assert mse < kan, (mse, kan)
    assert isinstance(nm.failures, int) and nm.failures == 0
    assert len(nm.solve_times) == 100 and all(t > 0 for t in nm.solve_times)
    assert ep.compute_time_s >= sum(nm.solve_times) > 0


@pytestmark_nmpc
def test_nmpc_zero_error_stays_zero(lemniscate):
    """The control terms act on the deviation from the feedforward, so on the reference the
    feedforward is the (zero-cost) optimum: exact tracking up to solver tolerance."""
    plant, ref, _ = lemniscate
    _, ep = _mse(NMPC(horizon=8), lemniscate, q0=ref.q[0].clone())
    e = robot_frame_error(torch.as_tensor(ep.q_ref), torch.as_tensor(ep.q))
    assert float(e.abs().max()) < 1e-9


@pytestmark_nmpc
@pytest.mark.parametrize("horizon", [5, 10])
def test_nmpc_honours_a_tight_wheel_speed_bound(lemniscate, horizon):
    """v_max = 0.8 m/s is below what the reference needs (1.345 m/s): the bound is active for
    much of the period, and NMPC still loses far less ground than the saturated Kanayama law."""
    nm = NMPC(horizon=horizon, v_max=0.8)
    mse, ep = _mse(nm, lemniscate)
    assert abs(ep.u).max() <= 0.8 + 1e-9
    assert (abs(ep.u) > 0.8 - 1e-6).any()  # the bound is active
    assert mse < 1.5 * NMPC_MSE_VMAX[horizon] and mse < KANAYAMA_MSE_VMAX / 4, mse
    assert isinstance(nm.failures, int)


@pytest.mark.parametrize("horizon", [0, -1, 2.5, True, None])
def test_nmpc_rejects_bad_horizon(horizon):
    with pytest.raises(ValueError, match="controller.tracker.horizon"):
        NMPC(horizon=horizon)


@pytest.mark.parametrize("kw, key", [(dict(v_max=math.nan), "v_max"), (dict(w_u=-1.0), "w_u"),
                                     (dict(w_pos=math.inf), "w_pos"), (dict(solver="x"), "solver"),
                                     (dict(hessian="bfgs"), "hessian"), (dict(Ts=0.0), "Ts")])
def test_nmpc_rejects_bad_parameters(kw, key):
    with pytest.raises(ValueError, match=f"controller.tracker.{key}"):
        NMPC(**kw)


@pytestmark_nmpc
def test_nmpc_checks_the_sample_time(lemniscate):
    plant, ref, q0 = lemniscate
    with pytest.raises(ValueError, match="Ts"):
        NMPC(horizon=2, Ts=0.05).reset(q0, ref)


@pytestmark_nmpc
def test_nmpc_failed_solve_falls_back_to_the_shifted_solution(lemniscate):
    """One SQP iteration cannot converge from the perturbed start: each failure counts and
    the command is the warm start's first move (at k = 0 the clipped feedforward)."""
    plant, ref, q0 = lemniscate
    nm = NMPC(horizon=4, v_max=1.0, max_iter=1)
    nm.reset(q0, ref)
    u = nm.act(0, q0, ref)
    assert nm.failures == 1 and isinstance(nm.failures, int)
    torch.testing.assert_close(u, _feedforward(ref, 0.306)[0].clamp(-1.0, 1.0))
    q = q0
    for k in range(1, 20):
        q = plant.step(q, u)
        u = nm.act(k, q, ref)
        assert torch.isfinite(u).all() and float(u.abs().max()) <= 1.0
    assert isinstance(nm.failures, int) and 1 <= nm.failures <= 20
    assert len(nm.solve_times) == 20


@pytestmark_nmpc
def test_nmpc_batch_is_solved_robot_by_robot(lemniscate):
    plant, ref, q0 = lemniscate
    qb = torch.stack([q0, q0 + torch.tensor([0.1, -0.05, 0.2], dtype=q0.dtype)])
    nb, n0, n1 = NMPC(horizon=5), NMPC(horizon=5), NMPC(horizon=5)
    nb.reset(qb, ref), n0.reset(qb[0], ref), n1.reset(qb[1], ref)
    q, qa, qc = qb, qb[0], qb[1]
    for k in range(5):
        ub = nb.act(k, q, ref)
        assert ub.shape == (2, 2)
        torch.testing.assert_close(ub[0], n0.act(k, qa, ref), rtol=0, atol=1e-9)
        torch.testing.assert_close(ub[1], n1.act(k, qc, ref), rtol=0, atol=1e-9)
        q, qa, qc = plant.step(q, ub), plant.step(qa, ub[0]), plant.step(qc, ub[1])
    assert len(nb.solve_times) == 10


@pytestmark_nmpc
def test_nmpc_ipopt_agrees_with_the_default_solver(lemniscate):
    """Same NLP, same local optimum: the solver choice changes time, not tracking."""
    plant, ref, q0 = lemniscate
    a, b = NMPC(horizon=5, v_max=1.0), NMPC(horizon=5, v_max=1.0, solver="ipopt")
    a.reset(q0, ref), b.reset(q0, ref)
    torch.testing.assert_close(a.act(0, q0, ref), b.act(0, q0, ref), rtol=0, atol=1e-5)


@pytestmark_nmpc
def test_nmpc_yaml_matches_the_defaults():
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    # the controller yamls interpolate ${robot.L} / ${robot.Ts}: resolve them beside the robot config
    root = OmegaConf.merge({"robot": OmegaConf.load(CONF.parent / "robot" / "unicycle.yaml")},
                           {"controller": OmegaConf.load(CONF / "nmpc.yaml")})
    cfg = root.controller
    assert cfg.kind == "nmpc"
    n, d = instantiate(cfg.tracker), NMPC()
    assert isinstance(n, NMPC)
    assert (n.H, n.L, n.Ts, n.v_max, n.w, n.solver_name, n.hessian, n.max_iter, n.tol) == \
        (d.H, d.L, d.Ts, d.v_max, d.w, d.solver_name, d.hessian, d.max_iter, d.tol)
