"""scripts/export.py and mobile_nn.policy.export: torch.export (.pt2), ONNX and legacy
TorchScript files that reproduce the PyTorch controller and predictor step."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from mobile_nn.checkpoint import save_checkpoint  # noqa: E402
from mobile_nn.models.elman import ModifiedElman  # noqa: E402
from mobile_nn.models.mlp import MLPController  # noqa: E402
from mobile_nn.policy import INPUT_NAMES, PREDICTOR_INPUT_NAMES, build_trajectory, export, load_policy  # noqa: E402
from mobile_nn.robot import Unicycle  # noqa: E402
from mobile_nn.scaling import Scaling  # noqa: E402

EXPORT = REPO / "scripts" / "export.py"
TOL = 1e-6
LEMNISCATE = {"_target_": "mobile_nn.trajectories.Lemniscate", "period": 10.0, "amplitude_x": 0.75,
              "amplitude_y": 1.0, "centre": [0.75, 0.0], "q0": [0.75, -0.1, 1.5707963267948966]}


def export_cli(*args, timeout=300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, str(EXPORT), *map(str, args)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A run directory as scripts/train.py leaves it, built from seeded untrained networks
    (what is tested is the export, not the training; and it keeps these tests off the
    trainer)."""
    d = tmp_path_factory.mktemp("export") / "run"
    d.mkdir()
    sc = Scaling.from_design((-0.4, 0.4), [[-1.0, -1.5, -4.0], [2.5, 1.5, 4.0]], 0.1, 0.306)
    save_checkpoint(d / "controller.pt", MLPController(sc, generator=torch.Generator().manual_seed(1)))
    save_checkpoint(d / "predictor.pt", ModifiedElman(sc, generator=torch.Generator().manual_seed(2)))
    cfg = {"robot": {"_target_": "mobile_nn.robot.Unicycle", "L": 0.306, "Ts": 0.1}, "trajectory": LEMNISCATE}
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    return d


@pytest.fixture(scope="module")
def recorded(run_dir):
    """100 controller inputs of a closed-loop run (perturbed start, so the error is not
    tiny) with the PyTorch outputs, and the predictor's inputs/states along it."""
    pol = load_policy(run_dir)
    plant = Unicycle(L=pol.L, Ts=pol.Ts)
    q = torch.tensor(pol.start_pose, dtype=torch.float64) + torch.tensor([0.1, -0.08, 0.3], dtype=torch.float64)
    pol.reset(q)
    rows = {n: [] for n in INPUT_NAMES}
    us, qs = [], [q]
    for k in range(100):
        qe = pol.reference.q_ext
        rows["pose"].append(q)
        rows["q_ref1"].append(qe[k + 1])
        rows["q_ref2"].append(qe[k + 2])
        rows["u_prev"].append(pol.u_prev.clone())
        u = torch.tensor(pol.step(q.tolist(), k * pol.Ts), dtype=torch.float64)
        us.append(u)
        q = plant.step(q, u)
        qs.append(q)
    inputs = {n: torch.stack(v) for n, v in rows.items()}
    with torch.no_grad():
        c = pol.controller
        want = c(c.features(*(inputs[n] for n in INPUT_NAMES)))
        u_all, q_all = torch.stack(us), torch.stack(qs)
        preds, (q_in, hco, h) = pol.predictor.record_states(u_all, q_all)
    torch.testing.assert_close(want, u_all, rtol=0, atol=1e-12)  # the batch call = the loop
    return {"inputs": inputs, "u": want, "pred_in": (u_all, q_in, hco, h), "pred_out": preds,
            "policy": pol}


def _check_predictor_step(step, recorded, hidden):
    """``step(u, q_in, hco, h) -> (q_next, hco, h)`` (torch tensors) against the recorded run."""
    u, q_in, hco_in, h_in = recorded["pred_in"]
    q_next, hco, h = step(u, q_in, hco_in, h_in)
    assert float((q_next - recorded["pred_out"]).abs().max()) <= TOL
    torch.testing.assert_close(hco[:-1], hco_in[1:], rtol=0, atol=TOL)
    torch.testing.assert_close(h[:-1], h_in[1:], rtol=0, atol=TOL)
    zeros = torch.zeros(1, hidden, dtype=torch.float64)  # one robot, from the initial state
    q1, _, _ = step(u[:1], q_in[:1], zeros, zeros)
    assert float((q1[0] - recorded["pred_out"][0]).abs().max()) <= TOL


# ---------------------------------------------------------------- pt2 (torch.export)
def test_pt2_matches_pytorch(run_dir, recorded, tmp_path):
    out = tmp_path / "policy.pt2"
    proc = export_cli(f"run={run_dir}", "format=pt2", f"out={out}")
    assert proc.returncode == 0, proc.stderr
    ppath = tmp_path / "policy.predictor.pt2"
    assert proc.stdout.split() == [str(out), str(ppath)]
    extra = {"mobile_nn.json": ""}
    m = torch.export.load(out, extra_files=extra).module()
    md = json.loads(extra["mobile_nn.json"])
    pol = recorded["policy"]
    assert md["format"] == "pt2" and md["Ts"] == pytest.approx(0.1) and md["L"] == pytest.approx(0.306)
    assert md["inputs"] == list(INPUT_NAMES) and md["predictor"]["hidden"] == pol.predictor.hidden
    assert md["predictor_file"] == ppath.name and md["dtype"] == "float64"
    assert build_trajectory(md["trajectory"]) == pol.trajectory  # enough to rebuild it
    x = recorded["inputs"]
    with torch.no_grad():
        got = m(*(x[n] for n in INPUT_NAMES))
        assert got.shape == (100, 2)
        assert float((got - recorded["u"]).abs().max()) <= TOL
        for i in (0, 37, 99):  # one robot (B = 1): the batch size is not baked in
            one = m(*(x[n][i:i + 1] for n in INPUT_NAMES))
            assert float((one[0] - recorded["u"][i]).abs().max()) <= TOL
        extra = {"mobile_nn.json": ""}
        step = torch.export.load(ppath, extra_files=extra).module()
        assert json.loads(extra["mobile_nn.json"]) == md
        _check_predictor_step(step, recorded, md["predictor"]["hidden"])


def test_pt2_batch_dimension_is_dynamic(run_dir, tmp_path):
    pol = load_policy(run_dir)
    (out,) = export(pol, tmp_path / "c.pt2", predictor=False)
    ep = torch.export.load(out)
    shapes = [n.meta["val"].shape for n in ep.graph.nodes if n.op == "placeholder" and n.name in INPUT_NAMES]
    assert len(shapes) == 4 and all(isinstance(s[0], torch.SymInt) for s in shapes)
    assert len({str(s[0]) for s in shapes}) == 1  # one batch size shared by the four inputs
    m = ep.module()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for B in (1, 3, 257):
            x = [torch.randn(B, 3 if n != "u_prev" else 2, generator=g, dtype=torch.float64) for n in INPUT_NAMES]
            want = pol.controller(pol.controller.features(*x))
            assert float((m(*x) - want).abs().max()) <= TOL


def test_pt2_float32(run_dir, recorded, tmp_path):
    out = tmp_path / "policy32.pt2"
    proc = export_cli(f"run={run_dir}", f"out={out}", "dtype=float32", "predictor=false")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(out)]  # no predictor file
    extra = {"mobile_nn.json": ""}
    m = torch.export.load(out, extra_files=extra).module()
    md = json.loads(extra["mobile_nn.json"])
    assert md["dtype"] == "float32" and "predictor" not in md and "predictor_file" not in md
    x = {n: v.float() for n, v in recorded["inputs"].items()}
    with torch.no_grad():
        got = m(*(x[n] for n in INPUT_NAMES))
    assert got.dtype == torch.float32
    assert float((got.double() - recorded["u"]).abs().max()) <= 1e-4


# ---------------------------------------------------------------- ONNX (dynamo exporter)
def test_onnx_matches_pytorch(run_dir, recorded, tmp_path):
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    out = tmp_path / "controller.onnx"
    proc = export_cli(f"run={run_dir}", "format=onnx", f"out={out}")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # the exporter's progress and warnings are kept quiet
    ppath = tmp_path / "controller.predictor.onnx"
    assert proc.stdout.split() == [str(out), str(ppath)]
    model = onnx.load(str(out))
    assert any(o.domain in ("", "ai.onnx") and o.version == 18 for o in model.opset_import)
    md = json.loads({p.key: p.value for p in model.metadata_props}["mobile_nn"])
    assert md["format"] == "onnx" and md["predictor_file"] == ppath.name and md["Ts"] == pytest.approx(0.1)
    assert build_trajectory(md["trajectory"]) == recorded["policy"].trajectory
    for v in (*model.graph.input, *model.graph.output):  # the batch axis is symbolic everywhere
        assert v.type.tensor_type.shape.dim[0].dim_param, v
    s = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in s.get_inputs()] == list(INPUT_NAMES)
    x = {n: v.numpy() for n, v in recorded["inputs"].items()}
    (got,) = s.run(["u"], x)
    assert got.shape == (100, 2)
    assert np.abs(got - recorded["u"].numpy()).max() <= TOL
    (one,) = s.run(None, {n: v[5:6] for n, v in x.items()})
    assert np.abs(one[0] - recorded["u"].numpy()[5]).max() <= TOL
    p = ort.InferenceSession(str(ppath), providers=["CPUExecutionProvider"])
    assert [i.name for i in p.get_inputs()] == list(PREDICTOR_INPUT_NAMES)

    def step(*args):
        return [torch.from_numpy(a) for a in p.run(None, dict(zip(PREDICTOR_INPUT_NAMES, (a.numpy() for a in args))))]

    _check_predictor_step(step, recorded, md["predictor"]["hidden"])


def test_onnx_angle_wrap_agrees_far_from_zero(run_dir, tmp_path):
    """The exported wrap of the heading error equals the PyTorch one for headings wound up
    by many turns (its 2 pi constant is kept in float64, not rounded to float32)."""
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from mobile_nn.policy import export_onnx

    pol = load_policy(run_dir)
    out = tmp_path / "c.onnx"
    assert export_onnx(pol, out, predictor=False) == [out]
    g = torch.Generator().manual_seed(3)
    B = 200
    pose = torch.randn(B, 3, generator=g, dtype=torch.float64)
    pose[:, 2] += torch.linspace(-60, 60, B, dtype=torch.float64)
    r1 = pose + 0.1 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    r1[:, 2] += torch.linspace(-90, 90, B, dtype=torch.float64)
    r2 = r1 + 0.05 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    up = torch.rand(B, 2, generator=g, dtype=torch.float64)
    with torch.no_grad():
        want = pol.controller(pol.controller.features(pose, r1, r2, up)).numpy()
    s = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    (got,) = s.run(None, dict(zip(INPUT_NAMES, (a.numpy() for a in (pose, r1, r2, up)))))
    assert np.abs(got - want).max() <= 1e-12


@pytest.mark.parametrize("v_max", [None, 0.3])
@pytest.mark.parametrize("fmt", ["pt2", "onnx"])
def test_feedforward_controller_exports(run_dir, tmp_path, fmt, v_max):
    """A controller with the reference chord's feedforward (controller.model.feedforward),
    and one bounded by its soft bound (controller.v_max; 0.3 m/s puts the chord on the tail),
    export too; export() itself compares the files with PyTorch before writing them."""
    if fmt == "onnx":
        for mod in ("onnx", "onnxruntime", "onnxscript"):
            pytest.importorskip(mod)
    d = tmp_path / "ff_run"
    d.mkdir()
    for f in ("predictor.pt", "config.yaml"):
        (d / f).write_bytes((run_dir / f).read_bytes())
    sc = Scaling.from_design((-0.4, 0.4), [[-1.0, -1.5, -4.0], [2.5, 1.5, 4.0]], 0.1, 0.306)
    ctrl = MLPController(sc, generator=torch.Generator().manual_seed(1), feedforward=True, L=0.306, Ts=0.1,
                         v_max=v_max)
    save_checkpoint(d / "controller.pt", ctrl)
    pol = load_policy(d)
    assert pol.controller.feedforward and pol.controller.v_max == v_max
    out = export(pol, tmp_path / f"c.{fmt}", fmt=fmt, predictor=False)
    assert out == [tmp_path / f"c.{fmt}"] and out[0].stat().st_size > 0


@pytest.mark.parametrize("kwargs, msg", [
    ({"fmt": "tflite"}, "format must be one of pt2, onnx, got 'tflite'"),
    ({"dtype": "int8"}, "dtype must be float64 or float32, got 'int8'"),
])
def test_export_bad_arguments(run_dir, tmp_path, kwargs, msg):
    with pytest.raises(ValueError) as e:
        export(load_policy(run_dir), tmp_path / "x", **kwargs)
    assert str(e.value) == msg
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("args, code, msg", [
    ((), 2, "run=<run dir> is required"),
    (("run",), 2, "key=value"),
    (("run=X", "format=tflite"), 2, "format='tflite': choose one of pt2, onnx"),
    (("run=X", "colour=red"), 2, "unknown argument 'colour'"),
    (("run=X", "dtype=int8"), 2, "dtype='int8'"),
    (("run=X", "predictor=maybe"), 2, "predictor='maybe'"),
])
def test_bad_arguments(args, code, msg):
    proc = export_cli(*args)
    assert proc.returncode == code
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and msg in lines[0], proc.stderr


def test_missing_or_broken_run(tmp_path, run_dir):
    proc = export_cli(f"run={tmp_path / 'nope'}")
    assert proc.returncode == 3
    assert proc.stderr.strip().splitlines() == [f"error: run directory not found: {tmp_path / 'nope'}"]
    d = tmp_path / "broken"
    d.mkdir()
    (d / "config.yaml").write_bytes((run_dir / "config.yaml").read_bytes())
    (d / "controller.pt").write_bytes(b"\x00garbage")
    proc = export_cli(f"run={d}")
    assert proc.returncode == 3
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "controller.pt" in lines[0]


def test_help():
    proc = export_cli("--help")
    assert proc.returncode == 0 and "format=pt2|onnx" in proc.stdout


def test_default_format_and_output_path(run_dir, tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    for name in ("controller.pt", "predictor.pt", "config.yaml"):
        (d / name).write_bytes((run_dir / name).read_bytes())
    proc = export_cli(f"run={d}")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(d / "policy.pt2"), str(d / "policy.predictor.pt2")]
    extra = {"mobile_nn.json": ""}
    torch.export.load(d / "policy.pt2", extra_files=extra)
    assert json.loads(extra["mobile_nn.json"])["format"] == "pt2"
