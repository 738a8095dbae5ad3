"""The modified Elman predictor (eq. 10-13) and the MLP controller (eq. 27-31)."""
import math

import pytest
import torch

from mobile_nn.models import GRUPredictor, MLPController, ModifiedElman, NARXPredictor
from mobile_nn.models.mlp import INPUTS

F64 = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _bipolar(x):
    return 2.0 / (1.0 + torch.exp(-x)) - 1.0


def _sequence(S=3, T=20, seed=11, q0=(0.75, -0.1, math.pi / 2)):
    g = _gen(seed)
    u = -0.4 + 1.8 * torch.rand((S, T, 2), generator=g, dtype=F64)
    q = torch.tensor(q0, dtype=F64) + 0.3 * torch.randn((S, T + 1, 3), generator=g, dtype=F64)
    return u, q


# ---------------------------------------------------------------- Elman predictor
def test_elman_default_is_5_6_6_3(scaling):
    p = ModifiedElman(scaling, generator=_gen())
    assert p.VH.shape == (6, 5)
    assert p.VC.shape == (6, 6)
    assert p.W.shape == (3, 6)
    assert p.Vb.shape == (6,) and p.Wb.shape == (3,)
    assert p.n_inputs == 5 and p.hidden == 6
    assert {n for n, _ in p.named_parameters()} == {"VH", "VC", "Vb", "W", "Wb"}


def test_alpha_beta_are_fixed_buffers_in_unit_interval(scaling):
    p = ModifiedElman(scaling, generator=_gen(), context_gain_max=2.0)
    sd = p.state_dict()
    assert "alpha" in sd and "beta" in sd
    params = dict(p.named_parameters())
    assert "alpha" not in params and "beta" not in params
    assert sd["alpha"].shape == (6,) and sd["beta"].shape == (6,)
    for name in ("alpha", "beta"):
        v = sd[name]
        assert (v >= 0).all() and (v <= 1).all()
    assert (p.beta / (1.0 - p.alpha) <= 2.0 + 1e-12).all()
    assert torch.allclose(p.context_gain(), p.beta / (1.0 - p.alpha))


@pytest.mark.parametrize("cap", [0.5, 2.0])
def test_context_gain_cap_clips_the_free_draw(scaling, cap):
    free = ModifiedElman(scaling, generator=_gen(3), context_gain_max=None)
    capped = ModifiedElman(scaling, generator=_gen(3), context_gain_max=cap)
    assert torch.equal(free.alpha, capped.alpha)
    assert torch.allclose(capped.beta, torch.minimum(free.beta, cap * (1 - free.alpha)), atol=0)
    assert (capped.context_gain() <= cap + 1e-12).all()


def test_context_gain_cap_binds_for_some_seed(scaling):
    # without a cap, gains above 2 occur (the paper's free draw); with it they never do
    gains = torch.cat([ModifiedElman(scaling, generator=_gen(s), context_gain_max=None).context_gain()
                       for s in range(10)])
    assert gains.max() > 2.0
    capped = torch.cat([ModifiedElman(scaling, generator=_gen(s), context_gain_max=2.0).context_gain()
                        for s in range(10)])
    assert capped.max() <= 2.0 + 1e-12


def test_trig_features_give_six_inputs(scaling):
    p = ModifiedElman(scaling, features="trig", generator=_gen())
    assert p.n_inputs == 6 and p.VH.shape == (6, 6)
    u, q = _sequence(S=2, T=5)
    x = p.inputs(u, q[:, :5])
    assert x.shape == (2, 5, 6)
    assert torch.allclose(x[..., 4], torch.cos(q[:, :5, 2])) and torch.allclose(x[..., 5], torch.sin(q[:, :5, 2]))
    # periodic in the heading
    q2 = q.clone()
    q2[..., 2] += 2 * math.pi
    s = p.initial_state((2,))
    assert torch.allclose(p.step(u[:, 0], q[:, 0], s)[0][..., :2], p.step(u[:, 0], q2[:, 0], s)[0][..., :2],
                          atol=1e-12)


def _hand_step(p, u, q_in, hco_prev, h_prev):
    """Eq. 10-13 written out, with the bipolar sigmoid as printed."""
    hco = p.alpha * hco_prev + p.beta * h_prev
    G = torch.cat(((u - p.scaling.u_centre) / p.scaling.u_scale,
                   (q_in - torch.tensor(p.scaling.q_centre, dtype=F64)) / torch.tensor(p.scaling.q_scale, dtype=F64)),
                  -1)
    h = _bipolar(p.VH @ G + p.VC @ hco - p.Vb)
    O = p.W @ h - p.Wb
    return q_in + torch.tensor(p.scaling.d_scale, dtype=F64) * O, hco, h


def test_context_recurrence_by_hand(scaling):
    p = ModifiedElman(scaling, generator=_gen(5))
    u, q = _sequence(S=1, T=15)
    u, q = u[0], q[0]
    state = p.initial_state(())
    assert all(torch.equal(s, torch.zeros(6, dtype=F64)) for s in state)
    hco_h, h_h = torch.zeros(6, dtype=F64), torch.zeros(6, dtype=F64)
    with torch.no_grad():
        for k in range(15):
            prev_hco, prev_h = state
            q_m, state = p.step(u[k], q[k], state)
            # hco(k) = alpha * hco(k-1) + beta * h(k-1)
            assert torch.allclose(state[0], p.alpha * prev_hco + p.beta * prev_h, atol=1e-14)
            q_hand, hco_h, h_h = _hand_step(p, u[k], q[k], hco_h, h_h)
            assert torch.allclose(q_m, q_hand, atol=1e-12)
            assert torch.allclose(state[0], hco_h, atol=1e-12)
            assert torch.allclose(state[1], h_h, atol=1e-12)
    assert h_h.abs().max() > 0  # the context really carried something


@pytest.mark.parametrize("S", [(3,), (), (2, 2)])
@pytest.mark.parametrize("parallel", [False, True], ids=["series-parallel", "parallel"])
def test_record_states_is_the_step_loop_for_any_leading_shape(scaling, S, parallel):
    # the identification stages train on these recordings (the parallel stage on the free
    # run): the one generic loop, over any leading shape, is the step-by-step recurrence
    p = ModifiedElman(scaling, generator=_gen(5))
    n = int(torch.tensor(S).prod()) if S else 1
    u, q = _sequence(S=n, T=20)
    u, q = u.reshape(S + (20, 2)), q.reshape(S + (21, 3))
    # teacher-forced, the input product is computed for all steps at once: the same sums
    # in another kernel, so equal to rounding, not to the bit
    same = torch.equal if parallel else (lambda a, b: torch.allclose(a, b, rtol=0, atol=1e-12))
    with torch.no_grad():
        pred, (q_in, hco, h) = p.record_states(u, None if parallel else q, q0=q[..., 0, :], parallel=parallel)
        assert pred.shape == q_in.shape == S + (20, 3) and hco.shape == h.shape == S + (20, 6)
        state, qk = p.initial_state(S), q[..., 0, :]
        for k in range(20):
            if not parallel:
                qk = q[..., k, :]
            assert same(q_in[..., k, :], qk)
            assert same(hco[..., k, :], state[0]) and same(h[..., k, :], state[1])
            qk, state = p.step(u[..., k, :], qk, state)
            assert same(pred[..., k, :], qk)


@pytest.mark.parametrize("kind", ["elman", "gru", "narx"])
def test_a_teacher_forced_record_is_the_step_loop_fed_its_input_drive(scaling, kind):
    # record_states hoists input_drive() out of the loop: the record is the loop that feeds each
    # step its slice, a step's own drive changes nothing, and a model without one records the plain loop
    p = {"elman": lambda: ModifiedElman(scaling, generator=_gen(2)), "gru": lambda: GRUPredictor(scaling),
         "narx": lambda: NARXPredictor(scaling)}[kind]()
    u, q = _sequence(S=3, T=12)
    with torch.no_grad():
        drive = p.input_drive(u, q[:, :12])
        assert (drive is None) == (kind != "elman")
        pred, _ = p.record_states(u, q)
        state = p.initial_state((3,))
        for k in range(12):
            if drive is not None:
                assert torch.equal(p.step(u[:, k], q[:, k], state, p.input_drive(u[:, k], q[:, k]))[0],
                                   p.step(u[:, k], q[:, k], state)[0])
            out, state = p.step(u[:, k], q[:, k], state, *(() if drive is None else (drive[:, k],)))
            assert torch.equal(pred[:, k], out)


def test_record_states_leaves_autograd_to_the_caller(scaling):
    p = ModifiedElman(scaling, generator=_gen(1))
    u, q = _sequence(S=2, T=6)
    pred, states = p.record_states(u, q)
    assert pred.requires_grad and all(s.requires_grad for s in states[1:])
    pred.sum().backward()
    assert p.VH.grad is not None and p.VH.grad.abs().sum() > 0
    with torch.no_grad():
        pred, states = p.record_states(u, q)
    assert not pred.requires_grad and not any(s.requires_grad for s in states)


def test_record_states_parallel_feeds_back_own_output(scaling):
    p = ModifiedElman(scaling, generator=_gen(2))
    u, q = _sequence(S=2, T=12)
    pred, (q_in, hco, h) = p.record_states(u, None, q0=q[:, 0], parallel=True)
    assert torch.equal(q_in[:, 0], q[:, 0])
    assert torch.allclose(q_in[:, 1:], pred[:, :-1], atol=0)
    state = p.initial_state((2,))
    qk = q[:, 0]
    with torch.no_grad():
        for k in range(12):
            qk, state = p.step(u[:, k], qk, state)
            assert torch.allclose(pred[:, k], qk, atol=1e-12)


def test_step_with_time_axis_reproduces_sequential_predictions(scaling):
    p = ModifiedElman(scaling, generator=_gen(4))
    u, q = _sequence(S=2, T=18)
    pred, (q_in, *state) = p.record_states(u, q)
    q_hat, _ = p.step(u, q_in, tuple(state))
    assert q_hat.shape == (2, 18, 3)
    assert torch.allclose(q_hat, pred, atol=1e-12, rtol=0)
    # it is the gradient path the trainer uses: it must depend on the weights
    q_hat.sum().backward()
    assert p.VH.grad is not None and p.VH.grad.abs().sum() > 0


def test_predictor_u_jacobian_matches_central_differences(scaling):
    p = ModifiedElman(scaling, generator=_gen(6))
    u, q = _sequence(S=1, T=8)
    _, (q_in, hco, h) = p.record_states(u, q)
    k = 5
    state = (hco[0, k], h[0, k])
    qk, uk = q_in[0, k], u[0, k].clone()
    f = lambda uu: p.step(uu, qk, state)[0]
    J = torch.autograd.functional.jacobian(f, uk)
    assert J.shape == (3, 2)
    eps = 1e-6
    J_fd = torch.empty(3, 2, dtype=F64)
    with torch.no_grad():
        for j in range(2):
            du = torch.zeros(2, dtype=F64)
            du[j] = eps
            J_fd[:, j] = (f(uk + du) - f(uk - du)) / (2 * eps)
    assert torch.allclose(J, J_fd, atol=1e-6, rtol=0)
    assert J.abs().max() > 1e-4  # not trivially zero


@pytest.mark.parametrize("kw, key", [
    (dict(hidden=0), "predictor.hidden"),
    (dict(hidden=-3), "predictor.hidden"),
    (dict(target="nope"), "predictor.target"),
    (dict(features="nope"), "predictor.features"),
    (dict(alpha_range=(0.5, 1.5)), "predictor.alpha_range"),
    (dict(beta_range=(-0.1, 0.5)), "predictor.beta_range"),
    (dict(context_gain_max=0.0), "predictor.context_gain_max"),
    (dict(activation="nope"), "activation"),
])
def test_elman_invalid_raises(scaling, kw, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        ModifiedElman(scaling, **kw)


# ---------------------------------------------------------------- MLP controller
def test_mlp_is_8_11_2(scaling):
    c = MLPController(scaling, generator=_gen())
    assert c.n_inputs == 8
    assert c.V.shape == (11, 8) and c.Vb.shape == (11,)
    assert c.W.shape == (2, 11) and c.Wb.shape == (2,)
    assert len(INPUTS["error"]) == len(INPUTS["paper"]) == 8
    z = torch.randn(4, 8, generator=_gen(1), dtype=F64)
    assert c(z).shape == (4, 2)


def test_mlp_hidden_activation_is_bipolar(scaling):
    c = MLPController(scaling, generator=_gen())
    x = torch.linspace(-30, 30, 601, dtype=F64)
    assert torch.allclose(c.act(x), _bipolar(x), atol=1e-14)
    z = torch.randn(5, 8, generator=_gen(2), dtype=F64)
    with torch.no_grad():
        hc = _bipolar(z @ c.V.T - c.Vb)
        expected = scaling.u_centre + scaling.u_scale * (hc @ c.W.T - c.Wb)
        assert torch.allclose(c(z), expected, atol=1e-12)


def _rigid(q, phi, t):
    """Rotate poses by phi about the origin and translate by t (the whole scene)."""
    c, s = math.cos(phi), math.sin(phi)
    x = c * q[..., 0] - s * q[..., 1] + t[0]
    y = s * q[..., 0] + c * q[..., 1] + t[1]
    return torch.stack((x, y, q[..., 2] + phi), -1)


@pytest.mark.parametrize("phi, t", [(0.7, (1.5, -2.0)), (-2.9, (-0.3, 0.4)), (4.0, (10.0, 5.0))])
def test_error_features_are_invariant_to_rigid_motion(scaling, phi, t):
    c = MLPController(scaling, inputs="error", generator=_gen())
    g = _gen(9)
    q = torch.randn(6, 3, generator=g, dtype=F64)
    r1 = q + 0.1 * torch.randn(6, 3, generator=g, dtype=F64)
    r2 = r1 + 0.1 * torch.randn(6, 3, generator=g, dtype=F64)
    u_prev = torch.randn(6, 2, generator=g, dtype=F64)
    z = c.features(q, r1, r2, u_prev)
    zt = c.features(_rigid(q, phi, t), _rigid(r1, phi, t), _rigid(r2, phi, t), u_prev)
    assert z.shape == (6, 8)
    assert torch.allclose(z, zt, atol=1e-12)
    # and they are really robot-frame errors: a world-frame error would change
    assert not torch.allclose(r1[..., :2] - q[..., :2], _rigid(r1, phi, t)[..., :2] - _rigid(q, phi, t)[..., :2],
                              atol=1e-3)


def test_paper_features_are_absolute(scaling):
    c = MLPController(scaling, inputs="paper", generator=_gen())
    q = torch.tensor([[0.2, 0.1, 0.3]], dtype=F64)
    r1 = torch.tensor([[0.3, 0.2, 0.4]], dtype=F64)
    u_prev = torch.zeros(1, 2, dtype=F64)
    z = c.features(q, r1, r1, u_prev)
    zt = c.features(_rigid(q, 0.5, (1.0, 0.0)), _rigid(r1, 0.5, (1.0, 0.0)), _rigid(r1, 0.5, (1.0, 0.0)), u_prev)
    assert z.shape == (1, 8)
    assert not torch.allclose(z, zt)


@pytest.mark.parametrize("kw, key", [
    (dict(hidden=0), "controller.model.hidden"),
    (dict(hidden=-1), "controller.model.hidden"),
    (dict(inputs="nope"), "controller.model.inputs"),
    (dict(activation="nope"), "activation"),
])
def test_mlp_invalid_raises(scaling, kw, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        MLPController(scaling, **kw)


# ---------------------------------------------------------------- the feedforward output
def _ff(scaling, seed=0, **kw):
    return MLPController(scaling, generator=_gen(seed), feedforward=True, L=0.306, Ts=0.1, **kw)


def _worst_position_error(c, traj, robot, n=100):
    """Largest distance to the reference of a robot that starts on it, driven by ``c``."""
    from mobile_nn.control import rollout

    ref = traj.reference(n, robot.Ts, dtype=F64)
    with torch.no_grad():
        q = rollout(c, robot, ref.q_ext, ref.q[0], n).q
    return float((q[:, :2] - ref.q[:, :2]).norm(dim=-1).max())


@pytest.mark.parametrize("radius, period", [(0.8, 15.0), (0.3, 6.0), (2.5, 30.0)])
def test_feedforward_keeps_a_robot_on_any_circle_with_any_weights(scaling, robot, radius, period):
    """On the reference, the deadbeat command is exact and the correction vanishes, so an
    untrained controller tracks circles it never saw (to rounding, which an untrained,
    possibly unstable feedback amplifies); the paper's MLP with the same weights drives off."""
    from mobile_nn.trajectories import Circle

    traj = Circle(radius=radius, period=period)
    for seed in range(3):
        assert _worst_position_error(_ff(scaling, seed), traj, robot) < 1e-8
        plain = MLPController(scaling, generator=_gen(seed))
        assert _worst_position_error(plain, traj, robot) > 0.1


def _on_reference_input(scaling, seed=3):
    """z of a robot on the reference, whose next chord is 5 cm with a 0.1 rad turn, and
    that chord's wheel speeds (L = 0.306 m, Ts = 0.1 s)."""
    ds = torch.tensor(scaling.d_scale, dtype=F64)
    chord = torch.tensor([0.05, 0.0, 0.1], dtype=F64)  # the next chord, in the body frame
    u_prev = torch.randn(2, generator=_gen(seed), dtype=F64)
    un = (u_prev - scaling.u_centre) / scaling.u_scale
    v, w = 0.05 / 0.1, 0.1 / 0.1
    return torch.cat((chord / ds, chord / ds, un)), torch.tensor([v + 0.153 * w, v - 0.153 * w], dtype=F64)


def test_feedforward_correction_vanishes_only_on_the_reference(scaling):
    """z on the reference (the error to q_r(k+1) is the next chord, straight ahead) gives
    that chord's wheel speeds whatever the weights; a lateral error brings the network in."""
    c = _ff(scaling)
    z_on, wheels = _on_reference_input(scaling)
    with torch.no_grad():
        assert torch.allclose(c(z_on), wheels, atol=1e-12)
        z_off = z_on.clone()
        z_off[1] = 0.02 / scaling.d_scale[1]
        assert not torch.allclose(c(z_off), c(z_on), atol=1e-3)


def test_adapting_can_move_the_command_on_the_reference(scaling):
    """Once adaptation begins, the network on the reference stays at the weights it began
    from, so changed weights move the command there (the offset a mismatch needs)."""
    from mobile_nn.tracking import NeuralTracker
    from mobile_nn.trajectories import Lemniscate

    c = _ff(scaling)
    z_on, wheels = _on_reference_input(scaling)
    with torch.no_grad():
        c.begin_adapting()
        assert torch.allclose(c(z_on), wheels, atol=1e-12)
        c.Wb.add_(0.1)
        assert not torch.allclose(c(z_on), wheels, atol=1e-3)
        fresh = _ff(scaling)
        fresh.load_state_dict(c.state_dict())
        assert torch.allclose(fresh(z_on), wheels, atol=1e-12)
    ref = Lemniscate().reference(10, 0.1, dtype=F64)
    for adapt in (False, True):
        c = _ff(scaling)
        NeuralTracker(c, ModifiedElman(scaling, generator=_gen()), adapt=adapt).reset(ref.q[0], ref)
        assert hasattr(c, "pinned_V") == adapt
        assert set(c.state_dict()) == set(_ff(scaling).state_dict())  # the pinned weights are not saved


def test_feedforward_bound_and_checkpoint(scaling, tmp_path):
    """v_max bounds the whole command, and a checkpoint rebuilds the same controller."""
    from mobile_nn.checkpoint import load_checkpoint, save_checkpoint
    from mobile_nn.models import from_checkpoint

    c = _ff(scaling, v_max=0.5)
    z = 5 * torch.randn(64, 8, generator=_gen(4), dtype=F64)
    with torch.no_grad():
        assert float(c(z).abs().max()) <= 0.5
        save_checkpoint(tmp_path / "c.pt", c)
        back = from_checkpoint(load_checkpoint(tmp_path / "c.pt"))
        assert back.feedforward and (back.L, back.Ts) == (0.306, 0.1)
        assert torch.equal(back(z), c(z))


@pytest.mark.parametrize("kw, key", [
    (dict(inputs="paper"), "controller.model.feedforward"),
    (dict(L=None), "controller.model.L"),
    (dict(Ts=0.0), "controller.model.Ts"),
])
def test_feedforward_invalid_raises(scaling, kw, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        MLPController(scaling, **{**dict(feedforward=True, L=0.306, Ts=0.1), **kw})
    with pytest.raises(ValueError, match="controller.model.feedforward must be true or false"):
        MLPController(scaling, feedforward="yes", L=0.306, Ts=0.1)


def test_metadata_is_plain(scaling):
    p = ModifiedElman(scaling, generator=_gen())
    c = MLPController(scaling, generator=_gen())
    assert p.metadata()["kind"] == "elman" and p.metadata()["n_inputs"] == 5
    assert c.metadata()["kind"] == "mlp" and c.metadata()["n_inputs"] == 8
    assert p.metadata()["scaling"] == scaling.as_dict()
