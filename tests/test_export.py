"""scripts/export.py: TorchScript and ONNX files that reproduce the PyTorch controller."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from mobile_nn.policy import INPUT_NAMES, PREDICTOR_INPUT_NAMES, load_policy  # noqa: E402
from mobile_nn.robot import Unicycle  # noqa: E402

EXPORT = REPO / "scripts" / "export.py"
TOL = 1e-6
# torch 2.13 marks torch.jit as deprecated in favour of torch.export; loading is what we test
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")


def export(*args, timeout=300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, str(EXPORT), *map(str, args)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def recorded(policy_run):
    """100 controller inputs of a closed-loop run (perturbed start, so the error is not
    tiny) with the PyTorch outputs, and the predictor's inputs/states along it."""
    pol = load_policy(policy_run)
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


# ---------------------------------------------------------------- TorchScript
def test_torchscript_matches_pytorch(policy_run, recorded, tmp_path):
    out = tmp_path / "policy.pt"
    proc = export(f"run={policy_run}", "format=torchscript", f"out={out}")
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and str(out) in proc.stdout
    extra = {"mobile_nn.json": ""}
    m = torch.jit.load(str(out), _extra_files=extra)
    md = json.loads(extra["mobile_nn.json"])
    assert md["format"] == "torchscript" and md["Ts"] == pytest.approx(0.1) and md["L"] == pytest.approx(0.306)
    assert md["inputs"] == list(INPUT_NAMES) and md["predictor"]["hidden"] == recorded["policy"].predictor.hidden
    from mobile_nn.policy import build_trajectory

    assert build_trajectory(md["trajectory"]) == recorded["policy"].trajectory  # enough to rebuild it
    x = recorded["inputs"]
    with torch.no_grad():
        got = m(*(x[n] for n in INPUT_NAMES))
        assert got.shape == (100, 2)
        assert float((got - recorded["u"]).abs().max()) <= TOL
        for i in (0, 37, 99):  # one robot (B = 1)
            one = m(*(x[n][i:i + 1] for n in INPUT_NAMES))
            assert float((one[0] - recorded["u"][i]).abs().max()) <= TOL
        # the predictor step, as a second method, on the states recorded along the run
        q_next, hco, h = m.predict(*recorded["pred_in"])
        assert float((q_next - recorded["pred_out"]).abs().max()) <= TOL
        q1, hco1, h1 = m.predict(recorded["pred_in"][0][:1], recorded["pred_in"][1][:1],
                                 torch.zeros(1, md["predictor"]["hidden"], dtype=torch.float64),
                                 torch.zeros(1, md["predictor"]["hidden"], dtype=torch.float64))
        assert float((q1[0] - recorded["pred_out"][0]).abs().max()) <= TOL
        torch.testing.assert_close(hco[:-1], recorded["pred_in"][2][1:], rtol=0, atol=TOL)
        torch.testing.assert_close(h[:-1], recorded["pred_in"][3][1:], rtol=0, atol=TOL)


def test_torchscript_float32(policy_run, recorded, tmp_path):
    out = tmp_path / "policy32.pt"
    proc = export(f"run={policy_run}", f"out={out}", "dtype=float32", "predictor=false")
    assert proc.returncode == 0, proc.stderr
    m = torch.jit.load(str(out))
    assert not hasattr(m, "predict")
    x = {n: v.float() for n, v in recorded["inputs"].items()}
    with torch.no_grad():
        got = m(*(x[n] for n in INPUT_NAMES))
    assert got.dtype == torch.float32
    assert float((got.double() - recorded["u"]).abs().max()) <= 1e-4


# ---------------------------------------------------------------- ONNX
def test_onnx_matches_pytorch(policy_run, recorded, tmp_path):
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    out = tmp_path / "controller.onnx"
    proc = export(f"run={policy_run}", "format=onnx", f"out={out}")
    assert proc.returncode == 0, proc.stderr
    ppath = tmp_path / "controller.predictor.onnx"
    assert out.is_file() and ppath.is_file()
    model = onnx.load(str(out))
    assert any(o.domain in ("", "ai.onnx") and o.version == 17 for o in model.opset_import)
    md = json.loads({p.key: p.value for p in model.metadata_props}["mobile_nn"])
    assert md["predictor_file"] == ppath.name and md["Ts"] == pytest.approx(0.1)
    s = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in s.get_inputs()] == list(INPUT_NAMES)
    x = {n: v.numpy() for n, v in recorded["inputs"].items()}
    (got,) = s.run(["u"], x)
    assert got.shape == (100, 2)
    assert np.abs(got - recorded["u"].numpy()).max() <= TOL
    (one,) = s.run(None, {n: v[5:6] for n, v in x.items()})
    assert np.abs(one[0] - recorded["u"].numpy()[5]).max() <= TOL
    p = ort.InferenceSession(str(ppath), providers=["CPUExecutionProvider"])
    feeds = dict(zip(PREDICTOR_INPUT_NAMES, (a.numpy() for a in recorded["pred_in"])))
    q_next, hco, h = p.run(None, feeds)
    assert np.abs(q_next - recorded["pred_out"].numpy()).max() <= TOL


def test_onnx_angle_wrap_agrees_far_from_zero(policy_run, tmp_path):
    """The exported wrap of the heading error (no float64 Atan in onnxruntime) equals
    atan2(sin, cos) for headings wound up by many turns."""
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    from mobile_nn.policy import export_onnx

    pol = load_policy(policy_run)
    out = tmp_path / "c.onnx"
    export_onnx(pol, out, predictor=False)
    g = torch.Generator().manual_seed(3)
    B = 200
    pose = torch.randn(B, 3, generator=g, dtype=torch.float64)
    pose[:, 2] += torch.linspace(-60, 60, B, dtype=torch.float64)
    r1 = pose + 0.1 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    r1[:, 2] += torch.linspace(-9, 9, B, dtype=torch.float64)
    r2 = r1 + 0.05 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    up = torch.rand(B, 2, generator=g, dtype=torch.float64)
    with torch.no_grad():
        want = pol.controller(pol.controller.features(pose, r1, r2, up)).numpy()
    s = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    (got,) = s.run(None, dict(zip(INPUT_NAMES, (a.numpy() for a in (pose, r1, r2, up)))))
    assert np.abs(got - want).max() <= TOL


# ---------------------------------------------------------------- the command line
@pytest.mark.parametrize("args, code, msg", [
    ((), 2, "run=<run dir> is required"),
    (("run",), 2, "key=value"),
    (("run=X", "format=tflite"), 2, "format='tflite'"),
    (("run=X", "colour=red"), 2, "unknown argument 'colour'"),
    (("run=X", "dtype=int8"), 2, "dtype='int8'"),
    (("run=X", "predictor=maybe"), 2, "predictor='maybe'"),
])
def test_bad_arguments(args, code, msg):
    proc = export(*args)
    assert proc.returncode == code
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and msg in lines[0], proc.stderr


def test_missing_or_broken_run(tmp_path, policy_run):
    proc = export(f"run={tmp_path / 'nope'}")
    assert proc.returncode == 3
    assert proc.stderr.strip().splitlines() == [f"error: run directory not found: {tmp_path / 'nope'}"]
    d = tmp_path / "broken"
    d.mkdir()
    (d / "config.yaml").write_bytes((policy_run / "config.yaml").read_bytes())
    (d / "controller.pt").write_bytes(b"\x00garbage")
    proc = export(f"run={d}")
    assert proc.returncode == 3
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "controller.pt" in lines[0]


def test_help():
    proc = export("--help")
    assert proc.returncode == 0 and "format=torchscript|onnx" in proc.stdout


def test_default_output_path(policy_run, tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    for name in ("controller.pt", "predictor.pt", "config.yaml"):
        (d / name).write_bytes((policy_run / name).read_bytes())
    proc = export(f"run={d}")
    assert proc.returncode == 0, proc.stderr
    assert (d / "policy_ts.pt").is_file()
