"""Property-based fuzzing (hypothesis) of the robot, the trajectories, the excitation, the
scenarios and the config validation: valid input gives finite, well-shaped output; invalid
input raises ValueError (ConfigError for a config) and nothing else."""
from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays, mutually_broadcastable_shapes

from mobile_nn.errors import ConfigError
from mobile_nn.robot import Unicycle
from mobile_nn.scenarios import Scenario
from mobile_nn.signals import HybridPRBS
from mobile_nn.trajectories import TRAJECTORIES

FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
MORE = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
F64 = torch.float64

# values that are wrong for most knobs (some are right for some: those must then work)
BAD = [0, -1, 0.0, -0.5, 1.5, math.nan, math.inf, -math.inf, "abc", "", None, True, False, [], [1.0],
       [1.0, 2.0], [1, 2, 3], [[0.0, 0.0]], [math.nan, 0.0], {"a": 1}, 1e308, -1e308, 10 ** 30, 2.5]
bad_values = st.sampled_from(BAD)


def finite(lo=-1e3, hi=1e3):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def _fields(cls):
    return [f.name for f in dataclasses.fields(cls)]


# ---------------------------------------------------------------- the robot
@FAST
@given(L=finite(1e-3, 10.0), Ts=finite(1e-4, 1.0), shapes=mutually_broadcastable_shapes(num_shapes=2, max_dims=3,
                                                                                        max_side=4),
       data=st.data())
def test_robot_step_finite_and_broadcast(L, Ts, shapes, data):
    """Poses (..., 3) and wheel speeds (..., 2) broadcast over their leading dimensions
    (either side may carry the batch)."""
    robot = Unicycle(L=L, Ts=Ts)
    (sq, su), out_shape = shapes.input_shapes, shapes.result_shape
    q = torch.as_tensor(data.draw(arrays(np.float64, sq + (3,), elements=finite())))
    u = torch.as_tensor(data.draw(arrays(np.float64, su + (2,), elements=finite())))
    nxt = robot.step(q, u)
    assert nxt.shape == out_shape + (3,) and nxt.dtype == F64
    assert torch.isfinite(nxt).all()
    # eq. 4 by hand
    v, w, th = torch.broadcast_tensors((u[..., 0] + u[..., 1]) / 2, (u[..., 0] - u[..., 1]) / L, q[..., 2])
    want = q + Ts * torch.stack((v * torch.cos(th), v * torch.sin(th), w), dim=-1)
    assert torch.allclose(nxt, want, rtol=1e-12, atol=1e-9)
    J = robot.jacobian_u(q)
    assert J.shape == tuple(sq) + (3, 2) and torch.isfinite(J).all()


def test_robot_step_broadcasts_one_command_over_a_batch_of_poses():
    robot = Unicycle()
    q = torch.zeros(4, 3, dtype=F64)
    u = torch.tensor([0.3, 0.1], dtype=F64)
    assert robot.step(q, u).shape == (4, 3)


@FAST
@given(L=finite(1e-2, 5.0), Ts=finite(1e-3, 0.5), batch=st.lists(st.integers(1, 3), max_size=2),
       n=st.integers(0, 8), data=st.data())
def test_robot_rollout_shapes(L, Ts, batch, n, data):
    robot = Unicycle(L=L, Ts=Ts)
    b = tuple(batch)
    q0 = torch.as_tensor(data.draw(arrays(np.float64, b + (3,), elements=finite(-10, 10))))
    u = torch.as_tensor(data.draw(arrays(np.float64, b + (n, 2), elements=finite(-5, 5))))
    q = robot.rollout(q0, u)
    assert q.shape == b + (n + 1, 3) and torch.isfinite(q).all()
    assert torch.equal(q[..., 0, :], q0)


@FAST
@given(key=st.sampled_from(["L", "Ts"]), value=bad_values)
def test_robot_invalid_raises_value_error_only(key, value):
    try:
        robot = Unicycle(**{key: value})
    except ValueError as e:
        assert f"robot.{key}" in str(e)
        return
    assert isinstance(value, (int, float)) and math.isfinite(value) and value > 0  # it was valid after all
    assert robot.step(torch.zeros(3, dtype=F64), torch.ones(2, dtype=F64)).isfinite().all()


# ---------------------------------------------------------------- trajectories
pair = st.tuples(finite(-5, 5), finite(-5, 5))
COMMON = {"period": finite(0.5, 60.0), "difference": st.sampled_from(["forward", "backward"]),
          "q0": st.none() | st.tuples(finite(-5, 5), finite(-5, 5), finite(-10, 10))}


@st.composite
def _points(draw):
    pts = draw(st.lists(pair, min_size=2, max_size=6))
    assume(all(math.hypot(a[0] - b[0], a[1] - b[1]) > 1e-3 for a, b in zip(pts, pts[1:])))
    return pts


@st.composite
def _rounded_square(draw):
    side = draw(finite(0.2, 4.0))
    return {"side": side, "corner_radius": side * draw(finite(0.01, 0.5))}


VALID = {
    "lemniscate": st.fixed_dictionaries({}, optional={
        "amplitude_x": finite(0.05, 3), "amplitude_y": finite(0.05, 3), "centre": pair, **COMMON}),
    "circle": st.fixed_dictionaries({}, optional={
        "radius": finite(0.05, 3), "centre": pair, "direction": st.sampled_from([1, -1]),
        "phase": finite(-10, 10), **COMMON}),
    "figure8": st.fixed_dictionaries({}, optional={
        "amplitude": finite(0.05, 3), "scale_y": finite(0.1, 3), "centre": pair, **COMMON}),
    "sinusoid": st.fixed_dictionaries({}, optional={
        "amplitude": finite(0.01, 3), "speed": finite(0.01, 2), "start": pair, **COMMON}),
    "line": st.fixed_dictionaries({}, optional={
        "start": pair, "heading": finite(-10, 10), "speed": finite(0.01, 2), **COMMON}),
    "rounded_square": st.builds(lambda a, b: {**a, **b}, _rounded_square(),
                                st.fixed_dictionaries({}, optional={"centre": pair, **COMMON})),
    "waypoints": st.fixed_dictionaries({"points": _points()}, optional={
        "speed": finite(0.05, 2), "period": st.none() | finite(0.5, 60), "q0": COMMON["q0"],
        "difference": COMMON["difference"]}),
}


def test_every_registered_trajectory_is_fuzzed():
    assert set(TRAJECTORIES) - {"mixed"} == set(VALID), "add a strategy for the new trajectory"


@st.composite
def _trajectory_case(draw):
    name = draw(st.sampled_from(sorted(VALID)))
    return name, draw(VALID[name])


@MORE
@given(case=_trajectory_case(), Ts=finite(0.01, 0.5), n=st.integers(1, 150), lookahead=st.integers(0, 10))
def test_trajectory_reference_finite_and_unwrapped(case, Ts, n, lookahead):
    name, params = case
    traj = TRAJECTORIES[name](**params)
    ref = traj.reference(n, Ts, lookahead=lookahead)
    assert ref.t.shape == (n + 1,) and ref.q.shape == (n + 1, 3)
    assert ref.q_ext.shape[0] == n + 1 + lookahead and ref.q_ext.shape[1] == 3
    for a in (ref.t, ref.q_ext, ref.v, ref.omega):
        assert torch.isfinite(a).all(), (name, params)
    dth = torch.diff(ref.q_ext[:, 2])
    assert (dth.abs() <= math.pi + 1e-9).all(), "heading is not unwrapped"
    q0 = traj.start_pose()
    assert len(q0) == 3 and all(math.isfinite(v) for v in q0)


@st.composite
def _bad_trajectory_case(draw):
    name = draw(st.sampled_from(sorted(VALID)))
    field = draw(st.sampled_from(_fields(TRAJECTORIES[name])))
    return name, {field: draw(bad_values)}


@MORE
@given(case=_bad_trajectory_case())
def test_trajectory_invalid_raises_value_error_only(case):
    name, params = case
    try:
        traj = TRAJECTORIES[name](**params)
    except ValueError as e:
        assert "trajectory." in str(e) and "\n" not in str(e)
        return
    ref = traj.reference(5, 0.1)  # accepted values must then work
    assert torch.isfinite(ref.q_ext).all() and torch.isfinite(ref.v).all(), (name, params)


# ---------------------------------------------------------------- excitation
@st.composite
def _excitation_case(draw):
    L, Ts = draw(finite(0.1, 1.0)), draw(finite(0.01, 0.2))
    n, lo = draw(st.integers(2, 30)), draw(finite(-1.0, 1.0))
    hi = lo + draw(finite(0.01, 1.0))
    h0 = draw(st.integers(1, 6))
    small = draw(finite(0.0, 0.1))
    q0 = (draw(finite(-2, 2)), draw(finite(-2, 2)), draw(finite(-3, 3)))
    kw = dict(n_patterns=n, n_sequences=draw(st.integers(1, 3)), level_range=(lo, hi),
              hold=(h0, h0 + draw(st.integers(0, 6))), small_amplitude=small, small_hold=draw(st.integers(1, 4)),
              q0=q0, batch=draw(st.integers(1, 64)), box=None)
    if draw(st.booleans()):
        # a box no realisation can leave (margin beyond the largest possible excursion): every
        # draw is accepted, so the test stays fast and the box is still checked
        vmax = max(abs(lo), abs(hi)) + small
        f = draw(finite(1.05, 2.0))
        m = (f * n * Ts * vmax + 1e-6, f * n * Ts * vmax + 1e-6, f * n * Ts * 2 * vmax / L + 1e-6)
        kw["box"] = (tuple(a - d for a, d in zip(q0, m)), tuple(a + d for a, d in zip(q0, m)))
    return Unicycle(L=L, Ts=Ts), kw


@FAST
@given(case=_excitation_case(), seed=st.integers(0, 2 ** 31))
def test_excitation_shapes_bounds_and_box(case, seed):
    robot, kw = case
    exc = HybridPRBS(**kw)
    d = exc.generate(robot, torch.Generator().manual_seed(seed))
    S, T = kw["n_sequences"], kw["n_patterns"]
    assert d.u.shape == (S, T, 2) and d.q.shape == (S, T + 1, 3) and d.trials >= S
    lo, hi = exc.u_range
    assert (d.u >= lo - 1e-12).all() and (d.u <= hi + 1e-12).all()
    q0 = torch.tensor(kw["q0"], dtype=F64)
    assert torch.equal(d.q[:, 0], q0.expand(S, 3))
    assert torch.allclose(d.q, robot.rollout(q0.expand(S, 3), d.u), rtol=0, atol=1e-12)
    if kw["box"] is not None:
        blo, bhi = (torch.tensor(b, dtype=F64) for b in kw["box"])
        assert ((d.q > blo) & (d.q < bhi)).all()


@MORE
@given(field=st.sampled_from(_fields(HybridPRBS)), value=bad_values)
def test_excitation_invalid_raises_value_error_only(field, value):
    try:
        HybridPRBS(**{field: value})
    except ValueError as e:
        assert f"excitation.{field}" in str(e) and "\n" not in str(e)


# ---------------------------------------------------------------- scenarios
knobs = st.fixed_dictionaries({}, optional={
    "periods": finite(0.1, 3), "q0_offset": st.tuples(finite(-1, 1), finite(-1, 1), finite(-1, 1)),
    "noise_std": st.tuples(finite(0, 0.1), finite(0, 0.1), finite(0, 0.1)),
    "v_max": st.none() | finite(0.01, 3), "seed": st.integers(0, 10 ** 6), "name": st.text(min_size=1, max_size=8),
    "disturbance": st.fixed_dictionaries({}, optional={
        "kind": st.sampled_from(["none", "constant", "step", "random"]), "value": st.tuples(finite(-1, 1), finite(-1, 1)),
        "time": finite(0, 10), "std": st.tuples(finite(0, 0.5), finite(0, 0.5))}),
    "mismatch": st.fixed_dictionaries({}, optional={
        "L": finite(-0.9, 2), "right_wheel": finite(-0.9, 2), "left_wheel": finite(-0.9, 2)}),
    "dynamics": st.fixed_dictionaries({}, optional={
        "kind": st.sampled_from(["none", "first_order", "pd"]), "mass": finite(0.1, 50), "inertia": finite(0.1, 50),
        "kp_v": finite(1, 200), "kp_w": finite(1, 200), "kd_v": finite(0, 5), "kd_w": finite(0, 5),
        "substeps": st.integers(1, 20)}),
})


@FAST
@given(kw=knobs, u=st.tuples(finite(-2, 2), finite(-2, 2)))
def test_scenario_valid_knobs_give_finite_actuation(kw, u):
    sc = Scenario(**kw)
    act = sc.actuation(Unicycle(), (), F64)
    q = torch.tensor([0.1, -0.2, 0.3], dtype=F64)
    for k in range(3):
        applied = act.apply(k, torch.tensor(u, dtype=F64))
        assert applied.shape == (2,) and torch.isfinite(applied).all()
        assert torch.isfinite(act.measure(q)).all()
    if sc.v_max is not None and sc.disturbance.kind == "none" and sc.dynamics.kind == "none":
        scale = torch.tensor([1 + sc.mismatch.right_wheel, 1 + sc.mismatch.left_wheel], dtype=F64)
        assert ((applied / scale).abs() <= sc.v_max + 1e-12).all()


NESTED = {"disturbance": ["kind", "value", "time", "std"], "mismatch": ["L", "right_wheel", "left_wheel"],
          "dynamics": ["kind", "mass", "inertia", "kp_v", "kp_w", "kd_v", "kd_w", "substeps"]}


@st.composite
def _bad_scenario(draw):
    where = draw(st.sampled_from(["top"] + list(NESTED)))
    if where == "top":
        return {draw(st.sampled_from([f for f in _fields(Scenario)])): draw(bad_values)}
    return {where: {draw(st.sampled_from(NESTED[where])): draw(bad_values)}}


@MORE
@given(kw=_bad_scenario())
def test_scenario_invalid_raises_value_error_only(kw):
    try:
        sc = Scenario(**kw)
    except ValueError as e:
        assert "scenario." in str(e) and "\n" not in str(e)
        return
    act = sc.actuation(Unicycle(), (), F64)  # accepted values must then work
    assert torch.isfinite(act.apply(0, torch.tensor([0.5, 0.4], dtype=F64))).all()


# ---------------------------------------------------------------- config validation
def _base_cfg():
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        return compose("config", overrides=["experiment=smoke"])


def _numeric_keys(node, prefix=""):
    from omegaconf import OmegaConf

    out = []
    for k, v in OmegaConf.to_container(node, resolve=True).items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _numeric_keys(node[k], key + ".")
        elif (isinstance(v, (int, float)) and not isinstance(v, bool)) or (
                isinstance(v, list) and v and all(isinstance(a, (int, float, list)) for a in v)):
            out.append(key)
    return out


BASE = _base_cfg()
NUMERIC_KEYS = _numeric_keys(BASE)
config_values = st.one_of(
    st.integers(-10, 10 ** 6), st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(["abc", "", None, True, False, "1e3"]),
    st.lists(st.floats(-10, 10) | st.sampled_from([math.nan, math.inf]), max_size=4),
    st.lists(st.lists(st.floats(-5, 5), min_size=3, max_size=3), min_size=1, max_size=3))


def test_numeric_keys_cover_the_config():
    for k in ("robot.Ts", "robot.L", "predictor.hidden", "controller.lr", "excitation.box", "excitation.hold",
              "controller.start_noise", "identification.series_parallel.epochs", "trajectory.period"):
        assert k in NUMERIC_KEYS, k


@MORE
@given(overrides=st.lists(st.tuples(st.sampled_from(NUMERIC_KEYS), config_values), min_size=1, max_size=3,
                          unique_by=lambda kv: kv[0]))
def test_config_validation_raises_config_error_only(overrides):
    from omegaconf import OmegaConf

    from mobile_nn.app import build_parts, validate

    cfg = copy.deepcopy(BASE)
    for key, value in overrides:
        OmegaConf.update(cfg, key, value, merge=False)
    try:
        validate(cfg)
        build_parts(cfg)
    except ConfigError as e:
        msg = str(e)
        assert msg and "\n" not in msg, msg
        if len(overrides) == 1:
            key = overrides[0][0]
            assert key in msg, (key, msg)
