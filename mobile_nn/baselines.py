"""Classical baselines behind the :class:`~mobile_nn.tracking.TrackingController` interface.

* :class:`Kanayama`: the tracking law of Kanayama et al. (ICRA 1990), a nonlinear
  state feedback on the robot-frame error plus the reference velocities as feedforward.
* :class:`NMPC`: nonlinear model-predictive control with CasADi on the nominal forward-Euler
  kinematics of :class:`~mobile_nn.robot.Unicycle`, wheel-speed bounds honoured.

Neither needs training. ``benchmarks/baselines_report.py`` runs both on the paper's
lemniscate and prints the numbers quoted in the docs (Baselines and comparison)."""
from __future__ import annotations

import math
import numbers
import time

import numpy as np
import torch

from .checks import number
from .errors import ConfigError
from .evaluation import run_episode
from .metrics import tracking_metrics
from .robot import Unicycle, body_to_wheels, robot_frame_error
from .scenarios import Scenario
from .tracking import TrackingController
from .trajectories import Lemniscate, Reference

__all__ = ["Kanayama", "NMPC", "KANAYAMA_TARGETS", "NMPC_SOLVERS", "NMPC_HESSIANS"]

KANAYAMA_TARGETS = ("current", "next")
NMPC_SOLVERS = ("sqp_qrqp", "sqp_qpoases", "sqp_osqp", "ipopt")
NMPC_HESSIANS = ("exact", "gauss-newton")


def _feedforward(ref: Reference, L: float) -> torch.Tensor:
    """Wheel speeds (M, 2) of the reference chords: driving these from q_r(0) with the
    Euler plant reproduces the (forward-difference) reference exactly."""
    return body_to_wheels(torch.stack((ref.v, ref.omega), dim=-1), L)


# --------------------------------------------------------------------------- Kanayama
class Kanayama(TrackingController):
    """Kanayama et al. 1990 tracking law, batched over leading dimensions.

    With e = (e_x, e_y, e_theta) = robot_frame_error(q_r, q)::

        v     = v_r cos(e_theta) + K_x e_x
        omega = omega_r + v_r (K_y e_y + K_theta sin(e_theta))

    then (v, omega) -> (V_R, V_L) with the wheel base ``L``.

    Args:
        K_x, K_theta: gains (>= 0). Defaults were tuned once on the paper's lemniscate
            from its start pose (``benchmarks/tune_kanayama.py``).
        K_y: lateral gain; ``None``: critically damped, K_theta^2 / 4 (the linearised lateral error has a double pole).
        L: distance between the wheels (m).
        v_max: wheel-speed bound (m/s); ``None`` = unbounded. A command beyond it is scaled down as a whole (both wheels
            by the same factor), which keeps the turning radius instead of distorting it as per-wheel clipping would.
        target: ``current`` uses q_r(k) with v_r(k), omega_r(k) (the law as published, sampled; with the
            forward-difference reference zero error stays zero); ``next`` uses q_r(k+1), as the neural controller does.
            See the docs for the comparison that chose ``current``."""

    name = "kanayama"

    def __init__(self, K_x: float = 5.0, K_theta: float = 8.0, K_y: float | None = None,
                 L: float = 0.306, v_max: float | None = None, target: str = "current", name: str | None = None):
        p, c = "controller.tracker.", ConfigError
        self.K_x, self.K_theta = number(p + "K_x", K_x, 0, error=c), number(p + "K_theta", K_theta, 0, error=c)
        self.K_y = self.K_theta ** 2 / 4.0 if K_y is None else number(p + "K_y", K_y, 0, error=c)
        self.L = number(p + "L", L, 0, strict=True, error=c)
        self.v_max = number(p + "v_max", v_max, 0, strict=True, none=True, error=c)
        if target not in KANAYAMA_TARGETS:
            raise ConfigError(f"controller.tracker.target must be one of {KANAYAMA_TARGETS}, got {target!r}")
        self.target = target
        if name is not None:
            self.name = name

    def act(self, k: int, q: torch.Tensor, ref: Reference) -> torch.Tensor:
        qe = ref.q_ext  # (M, 3), or (B, M, 3) for a batch of references
        j = min(k + (1 if self.target == "next" else 0), qe.shape[-2] - 1)
        i = min(k, ref.v.shape[-1] - 1)
        q_r = qe[..., j, :].to(q)
        v_r, w_r = ref.v[..., i].to(q), ref.omega[..., i].to(q)
        e = robot_frame_error(q_r, q)
        ex, ey, eth = e[..., 0], e[..., 1], e[..., 2]
        v = v_r * torch.cos(eth) + self.K_x * ex
        w = w_r + v_r * (self.K_y * ey + self.K_theta * torch.sin(eth))
        u = body_to_wheels(torch.stack((v, w), dim=-1), self.L)
        if self.v_max is not None:
            peak = u.abs().amax(dim=-1, keepdim=True)
            u = u * torch.clamp(self.v_max / peak.clamp_min(1e-300), max=1.0)
            u = u.clamp(-self.v_max, self.v_max)  # exact bound despite rounding
        return u


# ------------------------------------------------------------------------------- NMPC
class NMPC(TrackingController):
    """Nonlinear MPC on the nominal Euler kinematics, one CasADi solver built once.

    At sample k, from the measured pose q(k), it chooses wheel speeds u(k..k+H-1) by
    minimising over the predicted poses q(k+1..k+H) of ``q(k+1) = q(k) + Ts f(q, u)``::

        sum_j  w_pos |p_r(k+j) - p(k+j)|^2 + w_theta wrap(theta_r - theta)^2   (x w_terminal at j = H)
             + w_u |d(k+j-1)|^2 + w_du |d(k+j-1) - d(k+j-2)|^2,   d = u - u_ff

    subject to |V_R|, |V_L| <= v_max, and applies the first move. ``u_ff`` are the reference's feedforward wheel speeds,
    so both control terms act on the correction d: its size (effort) and its change from sample to sample (rate); d(k-1)
    is the correction applied at the previous sample (zero before k = 0). On the reference the feedforward costs exactly
    zero, so zero tracking error stays zero (a plain rate term on u would fight the changing feedforward and leave a
    small steady error). The position error is world-frame (its norm equals the robot-frame one). Reference samples past
    the end of ``ref.q_ext`` are held at the last one.

    Each solve is warm-started from the previous solution shifted by one step (last move repeated). A solve whose status
    is not success counts in ``failures`` and the controller applies the shifted previous solution instead (at k = 0:
    the feedforward clipped to the bound); it never returns NaN. ``solve_times`` holds the wall time of every solve (one
    entry per robot per sample; ``solve_cpu_times`` the same in thread CPU time, which leaves out time the OS scheduled
    other work). Batches are solved robot by robot, each with its own warm start.

    Args:
        horizon: H >= 1 steps.
        L, Ts: nominal model (must match the reference's Ts).
        v_max: wheel-speed bound (m/s), ``None`` = unbounded.
        w_pos, w_theta, w_terminal, w_u, w_du: cost weights (>= 0).
        solver: ``sqp_qrqp`` (default: CasADi ``sqpmethod`` with CasADi's dense active-set ``qrqp`` for the QPs),
            ``sqp_qpoases``, ``sqp_osqp`` (the same SQP with another QP solver) or ``ipopt`` (interior point). The docs
            give the measurements behind the default.
        hessian: SQP only: ``exact`` (default; negative eigenvalues reflected) or ``gauss-newton`` (2 J_r^T J_r of the
            residuals; converges slowly when the residuals stay large, e.g. under a tight v_max).
        max_iter: iteration cap of the solver (SQP iterations or IPOPT iterations).
        tol: IPOPT tolerance (ignored by the SQP solvers, which use their own)."""

    name = "nmpc"

    def __init__(self, horizon: int = 8, L: float = 0.306, Ts: float = 0.1, v_max: float | None = None,
                 w_pos: float = 1.0, w_theta: float = 1.0, w_terminal: float = 1.0, w_u: float = 1e-3,
                 w_du: float = 1e-3, solver: str = "sqp_qrqp", hessian: str = "exact", max_iter: int = 100,
                 tol: float = 1e-8, name: str | None = None):
        p, c = "controller.tracker.", ConfigError
        for key, v in (("horizon", horizon), ("max_iter", max_iter)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ConfigError(f"{p}{key} must be an integer >= 1, got {v!r}")
        for key, v, known in (("solver", solver, NMPC_SOLVERS), ("hessian", hessian, NMPC_HESSIANS)):
            if v not in known:
                raise ConfigError(f"{p}{key} must be one of {known}, got {v!r}")
        self.H = int(horizon)
        self.L, self.Ts = number(p + "L", L, 0, strict=True, error=c), number(p + "Ts", Ts, 0, strict=True, error=c)
        self.v_max = number(p + "v_max", v_max, 0, strict=True, none=True, error=c)
        self.w = {k: number(p + k, v, 0, error=c) for k, v in
                  dict(w_pos=w_pos, w_theta=w_theta, w_terminal=w_terminal, w_u=w_u, w_du=w_du).items()}
        self.solver_name, self.hessian, self.max_iter = solver, hessian, int(max_iter)
        self.tol = number(p + "tol", tol, 0, strict=True, error=c)
        if name is not None:
            self.name = name
        self.solve_times: list[float] = []
        self.solve_cpu_times: list[float] = []
        self._build()

    # -- the one solver ----------------------------------------------------------------
    def _build(self) -> None:
        try:
            import casadi as ca
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError("controller=nmpc needs CasADi: pip install casadi==3.8.2") from exc
        H, L, Ts, w = self.H, self.L, self.Ts, self.w
        U = ca.SX.sym("U", 2, H)
        q0 = ca.SX.sym("q0", 3)
        q_ref = ca.SX.sym("q_ref", 3, H)      # q_r(k+1 .. k+H)
        u_ff = ca.SX.sym("u_ff", 2, H)        # feedforward u(k .. k+H-1)
        d_last = ca.SX.sym("d_last", 2)       # u(k-1) - u_ff(k-1), applied at k-1
        # the cost is a sum of squares, J = |r|^2, of these weighted residuals
        res, q, d_prev = [], q0, d_last
        for j in range(H):
            u = U[:, j]
            v, om = (u[0] + u[1]) / 2, (u[0] - u[1]) / L
            q = q + Ts * ca.vertcat(v * ca.cos(q[2]), v * ca.sin(q[2]), om)
            d = q_ref[:, j] - q
            dth = ca.atan2(ca.sin(d[2]), ca.cos(d[2]))
            scale = w["w_terminal"] if j == H - 1 else 1.0
            res += [math.sqrt(scale * w["w_pos"]) * d[:2], math.sqrt(scale * w["w_theta"]) * dth,
                    math.sqrt(w["w_u"]) * (u - u_ff[:, j]), math.sqrt(w["w_du"]) * ((u - u_ff[:, j]) - d_prev)]
            d_prev = u - u_ff[:, j]
        r, x, P = ca.vertcat(*res), ca.vec(U), ca.vertcat(q0, ca.vec(q_ref), ca.vec(u_ff), d_last)
        nlp = {"x": x, "p": P, "f": ca.sumsqr(r)}
        if self.solver_name == "ipopt":
            opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
                    "ipopt.max_iter": self.max_iter, "ipopt.tol": self.tol, "error_on_fail": False}
            self._solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        else:
            qp = self.solver_name.split("_", 1)[1]
            qp_opts = {"qpoases": {"printLevel": "none"}, "osqp": {"osqp": {"verbose": False}},
                       "qrqp": {"print_iter": False, "print_header": False, "print_info": False}}[qp]
            # The QP needs a positive definite Hessian: the exact one (nonconvex cost) has
            # its negative eigenvalues reflected; a longer backtracking line search (20
            # instead of 3 trials) keeps the full SQP step from running off when few
            # bounds are active. Both settings were needed for a near-zero failure rate.
            opts = {"qpsol": qp, "qpsol_options": {**qp_opts, "error_on_fail": False}, "print_header": False,
                    "print_iteration": False, "print_status": False, "print_time": False, "max_iter": self.max_iter,
                    "error_on_fail": False, "convexify_strategy": "eigen-reflect", "max_iter_ls": 20}
            if self.hessian == "gauss-newton":
                # 2 Jr^T Jr: positive semi-definite by construction
                lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", 0)
                Jr = ca.jacobian(r, x)
                opts["hess_lag"] = ca.Function("nlp_hess_l", [x, P, lam_f, lam_g], [lam_f * 2 * ca.mtimes(Jr.T, Jr)],
                                               ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
            self._solver = ca.nlpsol("nmpc", "sqpmethod", nlp, opts)
        bound = math.inf if self.v_max is None else self.v_max
        self._lbx, self._ubx = np.full(2 * H, -bound), np.full(2 * H, bound)

    # -- interface ---------------------------------------------------------------------
    def reset(self, q0: torch.Tensor, ref: Reference) -> None:
        super().reset(q0, ref)
        if abs(ref.Ts - self.Ts) > 1e-12:
            raise ConfigError(f"controller.tracker.Ts={self.Ts} does not match the reference's sample time {ref.Ts}")
        self.solve_times, self.solve_cpu_times = [], []
        n = int(np.prod(q0.shape[:-1]))
        # reference poses (B, M, 3) and feedforward (B, M-1, 2) per robot (shared or batched)
        rq, ru = (a.detach().cpu().double().numpy().reshape(-1, *a.shape[-2:])
                  for a in (ref.q_ext, _feedforward(ref, self.L)))
        if rq.shape[0] not in (1, n):
            raise ValueError(f"NMPC: {rq.shape[0]} references for {n} robots")
        self._ref_q, self._ref_u = (np.broadcast_to(a, (n,) + a.shape[1:]) for a in (rq, ru))
        # warm starts (B, H, 2): the clipped feedforward, before the first solve
        self._U = np.stack([self._clip(self._window(self._ref_u[b], 0, self.H)) for b in range(n)])
        self._d_last = np.zeros((n, 2))  # no correction before k = 0

    def act(self, k: int, q: torch.Tensor, ref: Reference) -> torch.Tensor:
        qb = q.detach().cpu().double().numpy().reshape(-1, 3)
        if qb.shape[0] != self._U.shape[0]:
            raise ValueError(f"NMPC was reset for {self._U.shape[0]} robots, got {qb.shape[0]}")
        out = np.empty((qb.shape[0], 2))
        for b in range(qb.shape[0]):
            q_ref = self._window(self._ref_q[b], k + 1, self.H)
            u_ff = self._window(self._ref_u[b], k, self.H)
            out[b] = self._solve_one(b, qb[b], q_ref, u_ff)
            self._d_last[b] = out[b] - u_ff[0]
        return torch.as_tensor(out, dtype=q.dtype, device=q.device).reshape(q.shape[:-1] + (2,))

    # -- helpers -----------------------------------------------------------------------
    @staticmethod
    def _window(a: np.ndarray, start: int, n: int) -> np.ndarray:
        return a[np.minimum(np.arange(start, start + n), a.shape[0] - 1)]

    def _clip(self, u: np.ndarray) -> np.ndarray:
        return u if self.v_max is None else np.clip(u, -self.v_max, self.v_max)

    def _solve_one(self, b: int, q: np.ndarray, q_ref: np.ndarray, u_ff: np.ndarray) -> np.ndarray:
        p = np.concatenate((q, q_ref.reshape(-1), u_ff.reshape(-1), self._d_last[b]))
        x0 = self._U[b].reshape(-1)  # (H, 2) row-major == vec of the (2, H) matrix
        t, c = time.perf_counter(), time.thread_time()
        try:
            sol = self._solver(x0=x0, p=p, lbx=self._lbx, ubx=self._ubx)
            U = np.asarray(sol["x"], dtype=float).reshape(self.H, 2)
            ok = bool(self._solver.stats().get("success", False)) and np.isfinite(U).all()
        except RuntimeError:  # a solver that throws counts as a failed solve
            U, ok = None, False
        self.solve_times.append(time.perf_counter() - t)
        self.solve_cpu_times.append(time.thread_time() - c)
        if ok:
            U = self._clip(U)
        else:
            self.failures += 1
            U = self._U[b]  # the warm start, i.e. the previous solution shifted once
        u = U[0].copy()
        self._U[b] = np.concatenate((U[1:], U[-1:]), axis=0)  # shifted: the next warm start
        return u


# ------------------------------------------------------------------- closed-loop runs
def _lemniscate_setup(n_steps: int = 100):
    """The paper's robot, reference and start pose (one period = 100 samples)."""
    plant, traj = Unicycle(L=0.306, Ts=0.1), Lemniscate()
    return plant, traj.reference(n_steps, plant.Ts), torch.tensor(traj.start_pose(), dtype=torch.float64)


def _run(tracker: TrackingController, plant: Unicycle, ref: Reference, q0: torch.Tensor):
    """One nominal closed-loop run through :func:`mobile_nn.evaluation.run_episode` (no
    noise, saturation, disturbance or mismatch); returns (episode, tracking metrics)."""
    with torch.no_grad():
        ep = run_episode(tracker, plant, ref, q0, Scenario())
    return ep, tracking_metrics(torch.as_tensor(ep.q_ref), torch.as_tensor(ep.q), torch.as_tensor(ep.u))
