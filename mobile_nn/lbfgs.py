"""L-BFGS with a strong-Wolfe line search over a batch of independent problems.

The algorithm is torch.optim.LBFGS's (minFunc's): the same two-loop recursion, the same
history rule (a pair is kept when y.s > 1e-10), the same first step, the same strong-Wolfe
bracketing and zoom with cubic interpolation and the same termination tests. What differs
is that the parameters may carry a leading *member* dimension P: every member is its own
problem with its own history, step sizes and line search, and the members move in lockstep,
so one closure call evaluates all of them at once (P independent models trained by one
stacked forward/backward pass). A member's iterates do not depend on the others, or on P:
all vector work is row-wise (``(a * b).sum(-1)``, never a dot over the batch), and the
per-member line-search logic runs on Python floats.

With ``batched=False`` the parameters have no member dimension and this is a plain
single-problem L-BFGS (P = 1). A single run whose loss is written out as a TorchScript
:class:`Objective` takes :meth:`BatchedLBFGS.step_objective`: the same step with the same
line search (:class:`_Wolfe`), compiled end to end, so its iterates are bit for bit those
of :meth:`BatchedLBFGS.step`, and those of the population member with its seed.
"""
from __future__ import annotations

import functools
import math
from typing import Callable, Dict, List, Sequence, Tuple

import torch

from .models.base import script, script_class
from .optimizer import TensorOptimizer

__all__ = ["BatchedLBFGS", "Objective"]


@functools.partial(script_class, interface=True)
class Objective:
    """A loss whose gradient is written out, for :meth:`BatchedLBFGS.step_objective`: a
    TorchScript class whose ``evaluate`` maps the flat parameters X (1, n) to the loss (1,)
    and the flat gradient (1, n), so a whole L-BFGS step runs without the interpreter."""

    def evaluate(self, X: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        pass


def _cubic_interpolate(x1: float, f1: float, g1: float, x2: float, f2: float, g2: float, lo: float,
                       hi: float) -> float:
    """Minimiser of the cubic through (x1, f1, g1), (x2, f2, g2), clamped to [lo, hi];
    the midpoint when the cubic is degenerate (coincident points, no real minimiser, an
    overflow), as torch's ``_cubic_interpolate`` ends up doing. Runs as Python (the
    population's lockstep search) and as TorchScript (the scripted step), so it has no
    operation that raises in one and not in the other."""
    if x1 - x2 != 0.0:
        d1 = g1 + g2 - 3 * (f1 - f2) / (x1 - x2)
        # d1 ** 2 would overflow (Python raises there, TorchScript gives inf): the midpoint
        if not abs(d1) > 1.3407807929942596e154:  # sqrt(sys.float_info.max)
            d2_square = d1 ** 2.0 - g1 * g2
            if d2_square >= 0:
                d2 = math.sqrt(d2_square)
                den = g2 - g1 + 2 * d2 if x1 <= x2 else g1 - g2 + 2 * d2
                if den != 0.0:
                    if x1 <= x2:
                        min_pos = x2 - (x2 - x1) * ((g2 + d2 - d1) / den)
                    else:
                        min_pos = x1 - (x1 - x2) * ((g1 + d2 - d1) / den)
                    if math.isfinite(min_pos):
                        r = min_pos
                        if lo > r:
                            r = lo
                        if hi < r:
                            r = hi
                        return r
    return (lo + hi) / 2.0


@script_class
class _Wolfe:
    """One member's strong-Wolfe line search (torch's / minFunc's bracketing and zoom) as
    a state machine, so that P members can search in lockstep and a scripted step can
    drive it too: evaluate at ``t``, pass f(t) and g(t).d to :meth:`tell`, which returns
    True when the search is over; then :meth:`result`. Gradients are referred to by
    evaluation number (-1: the start point), so no vectors are kept here."""

    def __init__(self, t: float, f: float, gtd: float, d_norm: float, max_ls: int, c1: float, c2: float,
                 tolerance_change: float):
        self.t, self.f, self.gtd, self.d_norm, self.max_ls = t, f, gtd, d_norm, max_ls
        self.c1, self.c2, self.tol = c1, c2, tolerance_change
        self.ev, self.evals, self.ls_iter = -1, 0, 0
        self.t_prev, self.f_prev, self.g_prev, self.gtd_prev = 0.0, f, -1, gtd
        self.zooming, self.done, self.insuf_progress = False, False, False
        self.bracket: List[float] = []
        self.bf: List[float] = []
        self.bg: List[int] = []
        self.bgtd: List[float] = []
        self.low, self.high = 0, 1

    def tell(self, f_new: float, gtd_new: float) -> bool:
        if self.evals > 0:
            self.ls_iter += 1
        self.ev += 1
        self.evals += 1
        t = self.t
        if self.zooming:
            lo, hi = self.low, self.high
            if f_new > (self.f + self.c1 * t * self.gtd) or f_new >= self.bf[lo]:
                self.bracket[hi], self.bf[hi], self.bg[hi], self.bgtd[hi] = t, f_new, self.ev, gtd_new
                self.low, self.high = (0, 1) if self.bf[0] <= self.bf[1] else (1, 0)
            else:
                if abs(gtd_new) <= -self.c2 * self.gtd:
                    self.done = True
                elif gtd_new * (self.bracket[hi] - self.bracket[lo]) >= 0:
                    self.bracket[hi], self.bf[hi] = self.bracket[lo], self.bf[lo]
                    self.bg[hi], self.bgtd[hi] = self.bg[lo], self.bgtd[lo]
                self.bracket[lo], self.bf[lo], self.bg[lo], self.bgtd[lo] = t, f_new, self.ev, gtd_new
            return self._zoom()
        if self.ls_iter < self.max_ls:
            if f_new > (self.f + self.c1 * t * self.gtd) or (self.ls_iter > 1 and f_new >= self.f_prev):
                self.bracket, self.bf = [self.t_prev, t], [self.f_prev, f_new]
                self.bg, self.bgtd = [self.g_prev, self.ev], [self.gtd_prev, gtd_new]
            elif abs(gtd_new) <= -self.c2 * self.gtd:
                self.bracket, self.bf, self.bg = [t], [f_new], [self.ev]
                self.done = True
            elif gtd_new >= 0:
                self.bracket, self.bf = [self.t_prev, t], [self.f_prev, f_new]
                self.bg, self.bgtd = [self.g_prev, self.ev], [self.gtd_prev, gtd_new]
            else:  # extrapolate
                self.t = _cubic_interpolate(self.t_prev, self.f_prev, self.gtd_prev, t, f_new, gtd_new,
                                            t + 0.01 * (t - self.t_prev), t * 10)
                self.t_prev, self.f_prev, self.g_prev, self.gtd_prev = t, f_new, self.ev, gtd_new
                return False
        else:
            self.bracket, self.bf, self.bg = [0.0, t], [self.f, f_new], [-1, self.ev]
        self.zooming = True
        self.low, self.high = (0, 1) if self.bf[0] <= self.bf[-1] else (1, 0)
        return self._zoom()

    def _zoom(self) -> bool:
        """The zoom loop's head: True when it ends, else the next trial point in ``t``."""
        if self.done or self.ls_iter >= self.max_ls:
            return True
        b0, b1 = self.bracket[0], self.bracket[1]
        if abs(b1 - b0) * self.d_norm < self.tol:
            return True
        t = _cubic_interpolate(b0, self.bf[0], self.bgtd[0], b1, self.bf[1], self.bgtd[1], b0 if b0 <= b1 else b1,
                               b1 if b0 <= b1 else b0)
        # keep away from the bracket's ends (minFunc's safeguard)
        b_hi = b1 if b1 > b0 else b0
        b_lo = b1 if b1 < b0 else b0
        eps = 0.1 * (b_hi - b_lo)
        if min(b_hi - t, t - b_lo) < eps:
            if self.insuf_progress or t >= b_hi or t <= b_lo:
                t = b_hi - eps if abs(t - b_hi) < abs(t - b_lo) else b_lo + eps
                self.insuf_progress = False
            else:
                self.insuf_progress = True
        else:
            self.insuf_progress = False
        self.t = t
        return False

    def result(self) -> Tuple[float, float, int, int]:
        """(accepted t, its loss, its evaluation number (-1: the start point), evaluations)."""
        return self.bracket[self.low], self.bf[self.low], self.bg[self.low], self.evals


def _two_loop_fn(G: torch.Tensor, S: torch.Tensor, Y: torch.Tensor, ro: torch.Tensor, H_diag: torch.Tensor,
              k: int) -> torch.Tensor:
    """The L-BFGS direction -H g for every member from the newest ``k`` history slots
    (S, Y (P, m, n), newest last; an empty slot has ro = 0 and zero vectors, so it changes
    nothing), row-wise, scripted: ~4m tiny ops with no interpreter between them."""
    m = S.shape[1]
    Ss, Ys, ros = S.unbind(1), Y.unbind(1), ro.unbind(1)
    q = -G
    al: list[torch.Tensor] = []
    for i in range(m - 1, m - 1 - k, -1):
        a = torch.linalg.vecdot(Ss[i], q) * ros[i]
        al.append(a)
        q = torch.addcmul(q, a.unsqueeze(1), Ys[i], value=-1.0)
    r = q * H_diag.unsqueeze(1)
    for j in range(k):
        i = m - k + j
        be = torch.linalg.vecdot(Ys[i], r) * ros[i]
        r = torch.addcmul(r, Ss[i], (al[k - 1 - j] - be).unsqueeze(1))
    return r


_two_loop = script(_two_loop_fn)  # plain above, so that _step_one can call it from TorchScript


# ---------------------------------------------------------------------------------------
# One problem (P = 1) with a written-out objective: the same step, scripted end to end.
# Every tensor op is the one :meth:`BatchedLBFGS.step` runs on its (1, n) rows and the
# line search is the same _Wolfe, so the iterates are the same bits; only the interpreter
# between them is gone.
# tests/test_lbfgs.py checks the two paths against each other with ==. The helpers are
# compiled as part of _step_one (which is what @script wraps).

def _evaluate_s(obj: Objective, X: torch.Tensor, Fs: List[torch.Tensor], Gs: List[torch.Tensor]):
    """Evaluate at X, keep the result, stop on a non-finite loss or gradient (the
    trainers' ``check_finite``)."""
    F, G = obj.evaluate(X)
    if not bool(torch.isfinite(torch.cat((F.reshape(1), G.reshape(-1)))).all()):
        if not bool(torch.isfinite(F).all()):
            raise RuntimeError("non-finite loss " + str(float(F.reshape(-1)[0])))
        raise RuntimeError("non-finite gradient")
    Fs.append(F)
    Gs.append(G)


@script
def _step_one(obj: Objective, X: torch.Tensor, st: Dict[str, torch.Tensor], lr: float, max_iter: int,
              max_eval: int, tol_grad: float, tol_change: float
              ) -> Tuple[torch.Tensor, torch.Tensor, Dict[str, torch.Tensor]]:
    """:meth:`BatchedLBFGS.step` for P = 1, scripted. Returns (loss at the start, the new
    X, the optimiser's new state) (a dict passed in is copied, so ``st`` is returned)."""
    Fs: List[torch.Tensor] = []
    Gs: List[torch.Tensor] = []
    _evaluate_s(obj, X, Fs, Gs)
    orig_f, G = Fs[0].clone(), Gs[0].clone()
    f = orig_f.clone()
    st["func_evals"] += 1
    current_evals = 1
    active = bool(G.abs().amax(1)[0] > tol_grad)
    n_iter = 0
    while n_iter < max_iter and active:
        n_iter += 1
        st["n_iter"] += 1
        first = int(st["n_iter"][0]) == 1
        d = st["d"]
        if not first:
            y = G - st["prev_g"]
            s = d * st["t"][:, None]
            ys = (y * s).sum(1)
            if bool(ys[0] > 1e-10):
                st["S"] = torch.cat((st["S"][:, 1:], s[:, None]), 1)
                st["Y"] = torch.cat((st["Y"][:, 1:], y[:, None]), 1)
                st["ro"] = torch.cat((st["ro"][:, 1:], (torch.reciprocal(ys) * 1.0)[:, None]), 1)
                st["H_diag"] = ys / (y * y).sum(1)
            k = int((st["ro"] != 0).sum(1).max())
            d = _two_loop_fn(G, st["S"], st["Y"], st["ro"], st["H_diag"], k)
        else:
            d = -G
        st["d"] = d
        st["prev_g"] = G
        st["prev_loss"] = f
        if first:
            t0 = torch.clamp(torch.reciprocal(G.abs().sum(1)) * 1.0, max=1.0) * lr
        else:
            t0 = torch.full_like(f, lr)
        gtd = (G * d).sum(1)
        if float(gtd[0]) > -tol_change:  # no descent left: stop, keeping t0 as the last step
            st["t"] = t0
            break
        x_init = X
        Fs = [f]
        Gs = [G]
        ls = _Wolfe(float(t0[0]), float(f[0]), float(gtd[0]), float(d.abs().amax(1)[0]), max_eval - current_evals,
                    1e-4, 0.9, tol_change)
        over = False
        while not over:  # evaluation k lands at Fs[k + 1]
            tv = torch.full([1], ls.t, dtype=X.dtype)
            _evaluate_s(obj, x_init + tv[:, None] * d, Fs, Gs)
            over = ls.tell(float(Fs[-1][0]), float((Gs[-1] * d).sum(1)[0]))
        t, _, pick, evals = ls.result()
        t_acc = torch.full_like(f, t)
        current_evals += evals
        st["func_evals"] += evals
        f = Fs[pick + 1]
        G = Gs[pick + 1]
        st["t"] = t_acc
        X = x_init + t_acc[:, None] * d
        opt_cond = bool(G.abs().amax(1)[0] <= tol_grad)
        small_step = bool((d * t_acc[:, None]).abs().amax(1)[0] <= tol_change)
        small_change = bool((f - st["prev_loss"]).abs()[0] < tol_change)
        active = current_evals < max_eval and not opt_cond and not small_step and not small_change
    return orig_f, X, st


class BatchedLBFGS(TensorOptimizer):
    """L-BFGS (strong-Wolfe line search) for P independent problems at once.

    Args:
        params: tensors to optimise; with ``batched=True`` each has a leading member
            dimension of the same size P.
        lr: the first trial step of each line search (torch's ``lr``).
        max_iter: iterations per :meth:`step`.
        max_eval: function evaluations per :meth:`step` and member (default 1.25 max_iter).
        tolerance_grad: a member stops when its largest gradient entry is at most this.
        tolerance_change: ... or when its step or loss change is below this.
        history_size: curvature pairs kept per member.
        batched: whether the parameters carry the member dimension.

    The closure must zero the gradients, compute the loss, backpropagate and return the
    per-member losses, shape (P,) (a scalar when not batched); since members share no
    parameters, backpropagating their sum gives each member its own gradient.
    """

    def __init__(self, params: Sequence[torch.Tensor], lr: float = 1.0, max_iter: int = 20,
                 max_eval: int | None = None, tolerance_grad: float = 1e-7,
                 tolerance_change: float = 1e-9, history_size: int = 20, batched: bool = False):
        super().__init__(params)
        if not self.params:
            raise ValueError("BatchedLBFGS needs at least one parameter")
        self.batched = bool(batched)
        self.P = int(self.params[0].shape[0]) if self.batched else 1
        if self.batched and any(p.dim() == 0 or p.shape[0] != self.P for p in self.params):
            raise ValueError("every batched parameter needs the same leading member dimension")
        self.n = sum(p[0].numel() if self.batched else p.numel() for p in self.params)
        self.param_groups = [{"lr": float(lr), "max_iter": int(max_iter),
                              "max_eval": int(max_eval) if max_eval is not None else int(max_iter) * 5 // 4,
                              "tolerance_grad": float(tolerance_grad),
                              "tolerance_change": float(tolerance_change),
                              "history_size": int(history_size)}]
        self.state: dict = {}

    # ------------------------------------------------------------------ flat views
    def _flat(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(self.P, -1) for p in self.params], 1)

    def _flat_grad(self) -> torch.Tensor:
        return torch.cat([torch.zeros_like(p).reshape(self.P, -1) if p.grad is None else p.grad.reshape(self.P, -1)
                          for p in self.params], 1)

    @torch.no_grad()
    def _set(self, X: torch.Tensor) -> None:
        o = 0
        for p in self.params:
            k = p.numel() // self.P
            p.copy_(X[:, o:o + k].reshape(p.shape))
            o += k

    # ------------------------------------------------------------------ state
    def _init_state(self, like: torch.Tensor) -> dict:
        P, n, m = self.P, self.n, self.param_groups[0]["history_size"]
        z = like.new_zeros
        return {"n_iter": torch.zeros(P, dtype=torch.long), "func_evals": torch.zeros(P, dtype=torch.long),
                "d": z((P, n)), "t": z(P), "S": z((P, m, n)), "Y": z((P, m, n)), "ro": z((P, m)),
                "H_diag": like.new_ones(P), "prev_g": z((P, n)), "prev_loss": z(P)}

    def state_dict(self) -> dict:
        return {"state": {k: v.clone() for k, v in self.state.items()},
                "param_groups": [dict(g) for g in self.param_groups]}

    def load_state_dict(self, sd: dict) -> None:
        self.state = {k: v.clone() for k, v in sd["state"].items()}
        self.param_groups[0].update(sd["param_groups"][0])

    # ------------------------------------------------------------------ step
    @torch.no_grad()
    def step(self, closure: Callable[[], torch.Tensor]) -> torch.Tensor:
        """Up to ``max_iter`` L-BFGS iterations per member; returns the losses (P,) (a
        scalar when not batched) at the start of the step, like torch's LBFGS."""
        g = self.param_groups[0]
        lr, max_iter, max_eval = float(g["lr"]), g["max_iter"], g["max_eval"]
        tol_grad, tol_change = g["tolerance_grad"], g["tolerance_change"]
        P = self.P

        def evaluate():
            with torch.enable_grad():
                loss = closure()
            return loss.detach().reshape(P).clone(), self._flat_grad().clone()

        orig_f, G = evaluate()
        f = orig_f.clone()
        X = self._flat()
        if not self.state:
            self.state = self._init_state(X)
        st = self.state
        st["func_evals"] += 1
        current_evals = [1] * P
        active = (G.abs().amax(1) > tol_grad).tolist()
        n_iter = 0
        while n_iter < max_iter and any(active):
            n_iter += 1
            A = torch.tensor(active)
            st["n_iter"] += A.long()
            first = A & (st["n_iter"] == 1)
            rest = A & (st["n_iter"] > 1)
            d = st["d"]
            if bool(rest.any()):
                y = G - st["prev_g"]
                s = d * st["t"][:, None]
                ys = (y * s).sum(1)
                upd = rest & (ys > 1e-10)
                if bool(upd.any()):
                    # newest pair at the end; the oldest drops out when the history is full
                    u3 = upd[:, None, None]
                    st["S"] = torch.where(u3, torch.cat((st["S"][:, 1:], s[:, None]), 1), st["S"])
                    st["Y"] = torch.where(u3, torch.cat((st["Y"][:, 1:], y[:, None]), 1), st["Y"])
                    st["ro"] = torch.where(upd[:, None], torch.cat((st["ro"][:, 1:], (1.0 / ys)[:, None]), 1),
                                           st["ro"])
                    st["H_diag"] = torch.where(upd, ys / (y * y).sum(1), st["H_diag"])
                # only the slots some member has filled (ro = 1/ys > 0 there; the others
                # would add exact zeros)
                k = int((st["ro"] != 0).sum(1).max())
                r = _two_loop(G, st["S"], st["Y"], st["ro"], st["H_diag"], k)
                d = torch.where(rest[:, None], r, d)
            if bool(first.any()):
                d = torch.where(first[:, None], -G, d)
            st["d"] = d
            st["prev_g"] = torch.where(A[:, None], G, st["prev_g"])
            st["prev_loss"] = torch.where(A, f, st["prev_loss"])
            t0 = torch.where(first, torch.clamp(1.0 / G.abs().sum(1), max=1.0) * lr,
                             torch.full_like(f, lr))
            gtd = (G * d).sum(1)
            flat = [a and gt > -tol_change for a, gt in zip(active, gtd.tolist())]
            if any(flat):  # no descent left: stop, keeping t0 as the last step (torch does)
                st["t"] = torch.where(torch.tensor(flat), t0, st["t"])
            active = [a and not fl for a, fl in zip(active, flat)]
            if not any(active):
                break
            # ---- line searches, all members' trial points evaluated together
            x_init = X
            d_norm = d.abs().amax(1).tolist()
            f_l, gtd_l, t0_l = f.tolist(), gtd.tolist(), t0.tolist()
            searches, req = {}, {}
            for i in range(P):
                if active[i]:
                    searches[i] = _Wolfe(t0_l[i], f_l[i], gtd_l[i], d_norm[i], max_eval - current_evals[i],
                                         1e-4, 0.9, tol_change)
                    req[i] = searches[i].t
            rounds_f, rounds_g, done = [], [], {}
            while req:
                tv = torch.zeros_like(f)
                mask = torch.zeros(P, dtype=torch.bool)
                for i, t in req.items():
                    tv[i] = t
                    mask[i] = True
                self._set(torch.where(mask[:, None], x_init + tv[:, None] * d, x_init))
                Fe, Ge = evaluate()
                rounds_f.append(Fe)
                rounds_g.append(Ge)
                fe, ge = Fe.tolist(), (Ge * d).sum(1).tolist()
                nxt = {}
                for i in req:
                    if searches[i].tell(fe[i], ge[i]):
                        done[i] = searches[i].result()
                    else:
                        nxt[i] = searches[i].t
                req = nxt
            # ---- take the accepted points
            t_acc = st["t"].clone()
            pick = torch.zeros(P, dtype=torch.long)  # 0: the start point, k: line-search round k
            ls = torch.zeros(P, dtype=torch.bool)
            for i, (t, _, ev, evals) in done.items():
                t_acc[i] = t
                pick[i] = ev + 1
                ls[i] = True
                current_evals[i] += evals
                st["func_evals"][i] += evals
            allF = torch.stack([f] + rounds_f)
            allG = torch.stack([G] + rounds_g)
            idx = torch.arange(P)
            f = torch.where(ls, allF[pick, idx], f)
            G = torch.where(ls[:, None], allG[pick, idx], G)
            st["t"] = t_acc
            X = torch.where(ls[:, None], x_init + t_acc[:, None] * d, x_init)
            self._set(X)
            # ---- termination, per member
            opt_cond = (G.abs().amax(1) <= tol_grad).tolist()
            small_step = ((d * t_acc[:, None]).abs().amax(1) <= tol_change).tolist()
            small_change = ((f - st["prev_loss"]).abs() < tol_change).tolist()
            active = [a and current_evals[i] < max_eval and not opt_cond[i] and not small_step[i]
                      and not small_change[i] for i, a in enumerate(active)]
        return orig_f if self.batched else orig_f.reshape(())

    @torch.no_grad()
    def step_objective(self, obj) -> torch.Tensor:
        """:meth:`step` for one problem (``batched=False``) whose loss and gradient come
        from ``obj``, an :class:`Objective` of the flat parameters: the same iterates bit
        for bit, the whole step in TorchScript. Raises FloatingPointError at a non-finite
        loss or gradient. Returns the loss at the start of the step (a scalar)."""
        if self.batched:
            raise ValueError("step_objective is for one problem (batched=False)")
        g = self.param_groups[0]
        X = self._flat()
        if not self.state:
            self.state = self._init_state(X)
        try:  # inference mode: ~15% less per-op overhead, and the state never meets autograd
            with torch.inference_mode():
                orig_f, X, st = _step_one(obj, X, self.state, float(g["lr"]), int(g["max_iter"]), int(g["max_eval"]),
                                      float(g["tolerance_grad"]), float(g["tolerance_change"]))
        except torch.jit.Error as e:
            msg = next((ln.split("RuntimeError: ", 1)[1] for ln in str(e).splitlines()
                        if "RuntimeError: non-finite" in ln), str(e).splitlines()[-1])
            raise FloatingPointError(msg) from None
        self.state = dict(st)
        self._set(X)
        return orig_f.reshape(())
