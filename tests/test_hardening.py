"""Hardening (README: Hardening): the divergence guard, crash-safe checkpoints and
resume after SIGKILL, determinism, safe (weights-only) loading, and output dirs that never
clobber each other.

The subprocess runs are shared through module-scoped fixtures and started two at a time
(smoke runs take a few seconds each, most of it Python start-up).
"""
from __future__ import annotations

import ast
import errno
import hashlib
import io
import json
import os
import pickletools
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from _util import train_env
from mobile_nn import checkpoint as ckpt
from mobile_nn.checkpoint import (StageCheckpoint, atomic_write_bytes, load_checkpoint, load_into,
                                  save_checkpoint)
from mobile_nn.errors import CheckpointError
from mobile_nn.identification import StageResult

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
TRAIN = REPO / "scripts" / "train.py"
EVALUATE = REPO / "scripts" / "evaluate.py"
SMOKE = ["experiment=smoke", "progress=false", "figures=false"]
RUN = [*SMOKE, "checkpoint.every=1"]  # every training run of this module (the kills, the reference)
STAGES = ("series_parallel", "parallel", "controller")
KILL_POINTS = ["series_parallel:2", "parallel:0", "controller:0", "controller:1"]


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=list(overrides))


_SMOKE_CFG = _compose("experiment=smoke")
EPOCHS = {"series_parallel": int(_SMOKE_CFG.identification.series_parallel.epochs),
          "parallel": int(_SMOKE_CFG.identification.parallel.epochs),
          "controller": int(_SMOKE_CFG.controller.epochs)}


# ---------------------------------------------------------------- helpers
def _cmd(script: Path, *args: str) -> list[str]:
    return [sys.executable, str(script), *args]


def _run(cmd: list[str], timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=REPO, env=env or train_env(), capture_output=True, text=True, timeout=timeout)


def _run_all(cmds: list[list[str]], workers: int = 2) -> list[subprocess.CompletedProcess]:
    with ThreadPoolExecutor(max_workers=workers) as ex:
        return list(ex.map(_run, cmds))


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def _numbers(m: dict) -> dict:
    """Everything in metrics.json except wall-clock timings."""
    return {k: v for k, v in m.items() if not k.startswith("timing_s.") and k != "tracking.step_time_s"}


def _rollout(run_dir: Path) -> dict:
    with np.load(run_dir / "rollout.npz") as z:
        return {k: z[k] for k in z.files}


def _same_arrays(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _tmp_files(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*.tmp"))


def _stage_state(run_dir: Path) -> dict:
    """stage -> (last checkpointed epoch, done) or None, from checkpoints/<stage>.pt."""
    out = {}
    for s in STAGES:
        p = run_dir / "checkpoints" / f"{s}.pt"
        out[s] = None
        if p.is_file():
            st = load_checkpoint(p)
            out[s] = (int(st["epoch"]), bool(st["done"]))
    return out


def _digest(p: Path) -> tuple:
    st = p.stat()
    return st.st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest()


def _epoch_steps(event_file: Path, stage: str) -> list[int]:
    """Epochs of ``stage`` that a TensorBoard event file logged."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    tag = "controller/tracking_mse" if stage == "controller" else f"predictor/{stage}_mse"
    steps = [ev.step for ev in EventFileLoader(str(event_file)).Load() for v in ev.summary.value if v.tag == tag]
    if stage != "controller" and steps:
        # metrics.json's predictor.<stage>_mse is logged under the same tag at step 0, once, at the end
        assert steps[-2:] != [0, 0] and steps[-1:] == [0], steps
        steps = steps[:-1]
    return steps


def _finite_state(sd: dict) -> bool:
    return all(torch.isfinite(v).all() for v in sd.values() if torch.is_tensor(v) and v.is_floating_point())


def _stderr_line(proc) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"stderr is not one line:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr + proc.stdout
    return lines[0]


# ---------------------------------------------------------------- shared runs
@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> list[Path]:
    """Two identical runs started at the same moment, their dirs from the default pattern
    (time with microseconds) inside a temp dir: determinism, no clobbering, and the
    uninterrupted reference of the resume tests."""
    root = tmp_path_factory.mktemp("pair")
    pattern = f"hydra.run.dir={root}/runs/${{now:%H-%M-%S-%f}}"
    cmd = _cmd(TRAIN, *RUN, pattern)
    procs = [subprocess.Popen(cmd, cwd=REPO, env=train_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-4000:]
    return sorted(d for d in (root / "runs").iterdir() if d.is_dir())


@pytest.fixture(scope="module")
def reference(pair) -> Path:
    assert len(pair) == 2
    return pair[0]


def _external_kill(run_dir: Path, rng: random.Random) -> tuple[int, float]:
    """Start a run and SIGKILL it from outside at a random moment after its first
    checkpoint file appears."""
    proc = subprocess.Popen(_cmd(TRAIN, *RUN, f"hydra.run.dir={run_dir}"), cwd=REPO, env=train_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = run_dir / "checkpoints" / "series_parallel.pt"
    deadline = time.monotonic() + 240
    while proc.poll() is None and not first.exists() and time.monotonic() < deadline:
        time.sleep(0.002)
    delay = rng.uniform(0.0, 0.6)
    time.sleep(delay)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=120)
    return proc.returncode, delay


@pytest.fixture(scope="module")
def killed(tmp_path_factory) -> dict:
    """Runs killed with SIGKILL at the four debug.kill_after points and once from outside,
    then resumed with ``scripts/train.py resume=<run dir>``."""
    root = tmp_path_factory.mktemp("kills")
    seed = random.SystemRandom().randrange(2 ** 32)
    dirs = {p: root / p.replace(":", "_") for p in KILL_POINTS}
    dirs["external"] = root / "external"
    with ThreadPoolExecutor(max_workers=2) as ex:
        ext = ex.submit(_external_kill, dirs["external"], random.Random(seed))
        kill_procs = dict(zip(KILL_POINTS, ex.map(
            lambda p: _run(_cmd(TRAIN, *RUN, f"debug.kill_after={p}", f"hydra.run.dir={dirs[p]}")), KILL_POINTS)))
        ext_rc, ext_delay = ext.result()
    out = {}
    for name, d in dirs.items():
        ck = d / "checkpoints"
        out[name] = {
            "dir": d,
            "rc": ext_rc if name == "external" else kill_procs[name].returncode,
            "stderr": "" if name == "external" else kill_procs[name].stderr,
            "state": _stage_state(d),
            "metrics_after_kill": (d / "metrics.json").exists(),
            "done_digests": {p.name: _digest(p) for p in ck.glob("*.pt") if load_checkpoint(p)["done"]},
            "events_before": set((d / "tb").glob("events.out.tfevents.*")),
            "resume_dir": root / f"resume_{d.name}",
            "info": f"external kill {ext_delay:.3f} s after the first checkpoint (rng seed {seed})",
        }
    resumes = _run_all([_cmd(TRAIN, f"resume={v['dir']}", f"hydra.run.dir={v['resume_dir']}", "progress=false")
                        for v in out.values()])
    for v, proc in zip(out.values(), resumes):
        v["resume"] = proc
    return out


# ---------------------------------------------------------------- 2. divergence guard
@pytest.fixture(scope="module")
def diverged(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("diverged")
    sgd = "optimizer._target_=torch.optim.SGD"
    cases = {"controller": ["controller/optimizer=sgd", "controller.lr=1e9"],
             "series_parallel": [f"identification.series_parallel.{sgd}",
                                 "~identification.series_parallel.optimizer.damping",  # an LM argument
                                 "identification.series_parallel.lr=1e4",  # finite for a step, then inf
                                 "identification.restarts=1"]}  # no multi-start pre-stage: this is the first
    procs = _run_all([_cmd(TRAIN, *RUN, *ov, f"hydra.run.dir={root / s}") for s, ov in cases.items()])
    return {s: (p, root / s) for s, p in zip(cases, procs)}


@pytest.mark.parametrize("stage", ["controller", "series_parallel"])
def test_divergence_stops_with_one_line_and_exit_3(diverged, stage):
    proc, run_dir = diverged[stage]
    assert proc.returncode == 3, proc.stderr[-3000:]
    line = _stderr_line(proc)
    assert line.startswith("error: training diverged") and repr(stage) in line, line
    m = _metrics(run_dir)
    assert m["status"] == "diverged"
    assert m["diverged.stage"] == stage
    assert isinstance(m["diverged.step"], int) and 0 <= m["diverged.step"] < EPOCHS[stage]
    assert f"step {m['diverged.step']}" in line and m["diverged.reason"]
    # a diverged run has no final models or rollout, and no temp file left behind
    assert not (run_dir / "predictor.pt").exists() and not (run_dir / "controller.pt").exists()
    assert not (run_dir / "rollout.npz").exists()
    assert _tmp_files(run_dir) == []


def test_divergence_keeps_the_good_stage_checkpoints(diverged, reference):
    """Stages finished before the divergence stay on disk, weights-only loadable, finite,
    and are the very weights an uninterrupted run of the same seed ends with."""
    _, run_dir = diverged["controller"]
    step = _metrics(run_dir)["diverged.step"]
    for s in ("series_parallel", "parallel"):
        st = torch.load(run_dir / "checkpoints" / f"{s}.pt", map_location="cpu", weights_only=True)
        assert st["done"] is True and _finite_state(st["state_dict"])
        assert np.isfinite(st["history"]).all()
    final = torch.load(run_dir / "checkpoints" / "parallel.pt", weights_only=True)["state_dict"]
    ref = torch.load(reference / "predictor.pt", weights_only=True)["state_dict"]
    assert final.keys() == ref.keys() and all(torch.equal(final[k], ref[k]) for k in ref)
    # the diverging stage's own checkpoint predates the divergence and holds finite numbers
    st = torch.load(run_dir / "checkpoints" / "controller.pt", weights_only=True)
    assert st["done"] is False and st["epoch"] < step
    assert _finite_state(st["state_dict"]) and np.isfinite(st["history"]).all()
    assert st["best_state"] is not None and _finite_state(st["best_state"])


def test_divergence_in_the_first_stage_keeps_its_last_checkpoint(diverged):
    _, run_dir = diverged["series_parallel"]
    step = _metrics(run_dir)["diverged.step"]
    files = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert files == ["series_parallel.pt"], files  # later stages never started
    st = torch.load(run_dir / "checkpoints" / "series_parallel.pt", weights_only=True)
    assert st["epoch"] < step and not st["done"]
    assert _finite_state(st["state_dict"]) and _finite_state(st["best_state"])
    assert max(map(max, st["history"])) <= 1e6  # only MSEs below the divergence bound were recorded


# ---------------------------------------------------------------- 3. checkpoints and resume
@pytest.mark.parametrize("point", KILL_POINTS)
def test_kill_after_kills_right_after_that_checkpoint(killed, point):
    k = killed[point]
    assert k["rc"] == -signal.SIGKILL, k["stderr"][-3000:]
    assert not k["metrics_after_kill"], "a SIGKILLed run cannot have finished its metrics.json"
    stage, epoch = point.split(":")
    i = STAGES.index(stage)
    assert k["state"][stage] == (int(epoch), False)
    for s in STAGES[:i]:
        assert k["state"][s] == (EPOCHS[s] - 1, True), k["state"]
    for s in STAGES[i + 1:]:
        assert k["state"][s] is None, k["state"]
    assert _tmp_files(k["dir"]) == []  # the kill came after the atomic write finished


def test_external_kill_landed_mid_run(killed):
    k = killed["external"]
    assert k["rc"] == -signal.SIGKILL, f"the run ended before the kill ({k['info']})"
    assert k["state"]["series_parallel"] is not None


@pytest.mark.parametrize("name", KILL_POINTS + ["external"])
def test_resume_gives_the_numbers_of_an_uninterrupted_run(killed, reference, name):
    k = killed[name]
    proc = k["resume"]
    assert proc.returncode == 0, f"{k['info']}\n{proc.stderr[-4000:]}"
    run_dir = k["dir"]
    got, want = _numbers(_metrics(run_dir)), _numbers(_metrics(reference))
    diff = sorted(key for key in got.keys() | want.keys() if got.get(key) != want.get(key))
    assert not diff, f"{name}: metrics differ in {diff} ({k['info']})"
    assert _same_arrays(_rollout(run_dir), _rollout(reference))
    for f in ("predictor.pt", "controller.pt"):
        a, b = load_checkpoint(run_dir / f)["state_dict"], load_checkpoint(reference / f)["state_dict"]
        assert all(torch.equal(a[key], b[key]) for key in b), f
    assert all(v is not None and v[1] for v in _stage_state(run_dir).values())
    # the resume continued in the original dir; its own Hydra dir held nothing and is gone
    assert not k["resume_dir"].exists()
    if name != "external":  # a kill in the middle of an atomic write may orphan a temp file
        assert _tmp_files(run_dir) == []


@pytest.mark.parametrize("name", KILL_POINTS + ["external"])
def test_resume_continues_where_the_checkpoints_stop(killed, name):
    """The resumed process trains only the epochs after the last checkpoint and leaves the
    checkpoints of finished stages untouched (so it really resumed, not restarted)."""
    k = killed[name]
    assert k["resume"].returncode == 0
    new = sorted(set((k["dir"] / "tb").glob("events.out.tfevents.*")) - k["events_before"])
    assert len(new) == 1, new
    for s in STAGES:
        st = k["state"][s]
        start = 0 if st is None else (EPOCHS[s] if st[1] else st[0] + 1)
        assert _epoch_steps(new[0], s) == list(range(start, EPOCHS[s])), (s, st, k["info"])
    for fname, digest in k["done_digests"].items():
        assert _digest(k["dir"] / "checkpoints" / fname) == digest, f"{fname} was rewritten"


def test_normal_runs_leave_no_temp_files(pair):
    for d in pair:
        assert _tmp_files(d) == []
        assert sorted(p.name for p in (d / "checkpoints").iterdir()) == [f"{s}.pt" for s in sorted(STAGES)]


class _HalfWriter:
    """A file object whose write() stores half of the data, then fails (disk full)."""

    def __init__(self, f):
        self.f = f

    def write(self, data):
        self.f.write(data[: len(data) // 2])
        self.f.flush()
        raise OSError(errno.ENOSPC, "No space left on device (injected)")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


@pytest.mark.parametrize("failure", ["write", "fsync", "replace", "interrupt"])
def test_atomic_write_failing_midway_keeps_the_old_file(tmp_path, monkeypatch, failure):
    target = tmp_path / "metrics.json"
    atomic_write_bytes(target, b"old and good\n")
    new = b"new " * 10000
    real_fdopen, real_fsync, real_replace = os.fdopen, os.fsync, os.replace
    seen = []

    def fdopen(fd, *a, **kw):
        f = real_fdopen(fd, *a, **kw)
        seen.append(True)
        return _HalfWriter(f) if failure == "write" else f

    def fsync(fd):
        real_fsync(fd)
        if failure == "fsync":
            raise OSError(errno.EIO, "I/O error (injected)")
        if failure == "interrupt":
            raise KeyboardInterrupt  # a BaseException, as when the user hits Ctrl-C mid-write

    def replace(src, dst):
        raise OSError(errno.EXDEV, "cannot rename (injected)")

    with monkeypatch.context() as m:
        m.setattr(ckpt.os, "fdopen", fdopen)
        m.setattr(ckpt.os, "fsync", fsync)
        if failure == "replace":
            m.setattr(ckpt.os, "replace", replace)
        with pytest.raises(KeyboardInterrupt if failure == "interrupt" else OSError):
            atomic_write_bytes(target, new)
    assert seen, "atomic_write_bytes no longer goes through os.fdopen; update this test"
    assert target.read_bytes() == b"old and good\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]  # temp file removed
    atomic_write_bytes(target, new)  # and the next write works
    assert target.read_bytes() == new and real_replace is os.replace


def test_failed_checkpoint_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "predictor.pt"
    model = torch.nn.Linear(3, 2)
    save_checkpoint(path, model)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        model.weight.add_(1.0)
    real_fdopen = os.fdopen
    with monkeypatch.context() as m:
        m.setattr(ckpt.os, "fdopen", lambda fd, *a, **kw: _HalfWriter(real_fdopen(fd, *a, **kw)))
        with pytest.raises(OSError):
            save_checkpoint(path, model)
        with pytest.raises(OSError):
            StageCheckpoint(tmp_path / "stage.pt").save(0, model, None, StageResult(1, history=[[1.0]]))
    sd = load_checkpoint(path)["state_dict"]
    assert all(torch.equal(sd[k], before[k]) for k in before)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["predictor.pt"]


def test_sigkill_during_a_write_never_replaces_the_good_file(tmp_path):
    """A real crash mid-write (no except clause runs): the target keeps its old content."""
    target = tmp_path / "checkpoints" / "parallel.pt"
    model = torch.nn.Linear(4, 3)
    save_checkpoint(target, model)
    good = target.read_bytes()
    ready = tmp_path / "ready"
    child = textwrap.dedent(f"""
        import os, sys, time
        sys.path.insert(0, {str(REPO)!r})
        import torch
        from mobile_nn import checkpoint as ckpt
        real_fsync = os.fsync
        def fsync(fd):  # the data is in the temp file; hang before the rename
            real_fsync(fd)
            open({str(ready)!r}, "w").close()
            time.sleep(600)
        ckpt.os.fsync = fsync
        ckpt.save_checkpoint({str(target)!r}, torch.nn.Linear(4, 3))
    """)
    proc = subprocess.Popen([sys.executable, "-c", child], env=train_env())
    deadline = time.monotonic() + 120
    while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert ready.exists(), "the child never reached the write"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert target.read_bytes() == good
    sd = load_checkpoint(target)["state_dict"]
    assert all(torch.equal(sd[k], v) for k, v in model.state_dict().items())
    # what the crash leaves is a hidden temp file next to it, never mistaken for the checkpoint
    others = sorted(p.name for p in target.parent.iterdir() if p.name != "parallel.pt")
    assert len(others) == 1 and others == sorted(p.name for p in target.parent.glob(".parallel.pt.*.tmp"))


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated", b"not a checkpoint at all"])
def test_unreadable_checkpoint_is_a_one_line_error(tmp_path, content):
    p = tmp_path / "controller.pt"
    p.write_bytes(content)
    with pytest.raises(CheckpointError) as ei:
        load_checkpoint(p)
    msg = str(ei.value)
    assert "\n" not in msg and str(p) in msg


# ---------------------------------------------------------------- 4. determinism
def test_two_runs_with_the_same_seed_are_bit_identical(pair):
    a, b = pair
    assert _numbers(_metrics(a)) == _numbers(_metrics(b))
    assert _same_arrays(_rollout(a), _rollout(b))
    for f in ("predictor.pt", "controller.pt", "checkpoints/parallel.pt"):
        sa, sb = load_checkpoint(a / f)["state_dict"], load_checkpoint(b / f)["state_dict"]
        assert all(torch.equal(sa[k], sb[k]) for k in sa), f


@pytest.fixture(scope="module")
def eval_pair(smoke_run, tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("eval_pair")
    args = [f"run={smoke_run}", "scenario=noise", "controller.adapt=true", "figures=false", "progress=false"]
    procs = _run_all([_cmd(EVALUATE, *args, f"hydra.run.dir={root / n}") for n in ("a", "b")])
    for p in procs:
        assert p.returncode == 0, p.stderr[-3000:]
    return [root / "a", root / "b"]


def test_two_evaluations_are_bit_identical(eval_pair):
    a, b = eval_pair
    ma, mb = _metrics(a), _metrics(b)
    assert ma["status"] == "ok" and ma["scenario"] == "noise"
    assert _numbers(ma) == _numbers(mb)
    ra, rb = _rollout(a), _rollout(b)
    assert _same_arrays(ra, rb)
    assert not np.array_equal(ra["q_measured"], ra["q"])  # the noise (a seeded RNG) was really on


# ---------------------------------------------------------------- 5. safe loading
class _RunsShell:
    """Unpickling this runs a shell command (what a malicious checkpoint would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class _RunsPython:
    """Unpickling this writes a file through builtins.exec."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import builtins

        return builtins.exec, (f"open({self.marker!r}, 'w').write('pwned')",)


def _evil_payload(run_dir: Path, gadget) -> dict:
    real = load_checkpoint(run_dir / "predictor.pt")
    return {"state_dict": real["state_dict"], "metadata": real["metadata"], "extra": gadget}


def _pickled_globals(path: Path) -> set[str]:
    """The ``module name`` globals a torch.save file's pickle refers to."""
    with zipfile.ZipFile(path) as z:
        data = z.read(next(n for n in z.namelist() if n.endswith("data.pkl")))
    return {str(arg) for op, arg, _ in pickletools.genops(data) if op.name == "GLOBAL"}


def test_the_library_loads_every_file_weights_only():
    """Every torch.load in the library and the scripts passes weights_only=True, and
    nothing unpickles by other means."""
    calls = []
    for path in sorted([*(REPO / "mobile_nn").rglob("*.py"), *(REPO / "scripts").glob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            name = f"{getattr(f.value, 'id', '?')}.{f.attr}" if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            where = f"{path.relative_to(REPO)}:{node.lineno}"
            kw = {k.arg: k.value for k in node.keywords}
            if name == "torch.load":
                calls.append(where)
                assert isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True, where
            assert name not in ("pickle.load", "pickle.loads", "dill.load", "joblib.load"), where
            if name == "np.load":
                assert not (isinstance(kw.get("allow_pickle"), ast.Constant) and kw["allow_pickle"].value), where
    assert calls, "no torch.load found; the check would pass vacuously"


def test_loading_a_run_goes_through_weights_only(smoke_run, reference, monkeypatch):
    from mobile_nn.app import load_run_models

    seen = []
    real = torch.load

    def spy(*a, **kw):
        seen.append(kw.get("weights_only"))
        return real(*a, **kw)

    monkeypatch.setattr(torch, "load", spy)
    load_run_models(smoke_run)
    for s in STAGES:
        StageCheckpoint(reference / "checkpoints" / f"{s}.pt", resume=True).load()
    assert len(seen) == 2 + len(STAGES) and all(v is True for v in seen), seen


@pytest.mark.parametrize("gadget", [_RunsShell, _RunsPython], ids=["os.system", "builtins.exec"])
def test_a_checkpoint_that_would_run_code_is_refused(smoke_run, tmp_path, gadget):
    run_dir = tmp_path / "evil_run"
    shutil.copytree(smoke_run, run_dir)
    marker = tmp_path / "PWNED"
    # control: the file really is a live exploit (a plain pickle load runs it)
    control_marker, control = tmp_path / "CONTROL", tmp_path / "control.pt"
    torch.save(_evil_payload(run_dir, gadget(control_marker)), control)
    torch.save(_evil_payload(run_dir, gadget(marker)), run_dir / "predictor.pt")
    torch.load(control, weights_only=False)
    assert control_marker.exists(), "the crafted payload does not execute; the test would be vacuous"
    assert any(g.endswith((" system", " exec")) for g in _pickled_globals(control)), _pickled_globals(control)

    with pytest.raises(CheckpointError) as ei:
        load_checkpoint(run_dir / "predictor.pt")
    msg = str(ei.value)
    assert "\n" not in msg and "predictor.pt" in msg and "weights-only" in msg, msg
    assert not marker.exists()
    # the resume path refuses it too
    bad_stage = run_dir / "checkpoints" / "parallel.pt"
    bad_stage.parent.mkdir(exist_ok=True)
    shutil.copy(run_dir / "predictor.pt", bad_stage)
    with pytest.raises(CheckpointError):
        StageCheckpoint(bad_stage, resume=True).load()
    assert not marker.exists()


def test_evaluate_refuses_a_code_running_checkpoint(smoke_run, tmp_path):
    run_dir = tmp_path / "evil_run"
    shutil.copytree(smoke_run, run_dir)
    marker = tmp_path / "PWNED"
    torch.save(_evil_payload(run_dir, _RunsShell(marker)), run_dir / "predictor.pt")
    out = tmp_path / "eval"
    proc = _run(_cmd(EVALUATE, f"run={run_dir}", "progress=false", f"hydra.run.dir={out}"), timeout=180)
    assert proc.returncode == 3, proc.stderr[-3000:]
    line = _stderr_line(proc)
    assert "predictor.pt" in line and "weights-only" in line, line
    assert not marker.exists()
    assert not (out / "metrics.json").exists()


@pytest.fixture(scope="module")
def hidden8_run(tmp_path_factory) -> Path:
    """A predictor trained with predictor.hidden=8 (in process: train_main on the composed config)."""
    from mobile_nn.app import train_main

    out = tmp_path_factory.mktemp("hidden8")
    cfg = _compose(*SMOKE, "predictor.hidden=8")
    train_main(cfg, out)
    return out


def test_a_checkpoint_of_other_layer_sizes_is_refused_naming_the_tensors(hidden8_run):
    from mobile_nn.app import build_parts
    from mobile_nn.scaling import Scaling

    path = hidden8_run / "predictor.pt"
    payload = load_checkpoint(path)
    assert payload["metadata"]["hidden"] == 8
    parts = build_parts(_compose(*SMOKE))  # hidden=6, what the config expects
    model = parts.make_predictor(scaling=Scaling(**payload["metadata"]["scaling"]))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(CheckpointError) as ei:
        load_into(model, payload, path)
    msg = str(ei.value)
    assert "\n" not in msg and str(path) in msg
    for name, tensor in model.state_dict().items():
        theirs = payload["state_dict"][name]
        if tuple(theirs.shape) != tuple(tensor.shape):  # every mismatching tensor, both shapes
            assert f"{name} has shape {tuple(theirs.shape)} in the file but {tuple(tensor.shape)}" in msg, msg
    n_in = model.n_inputs  # [VR, VL] and the pose features of the configured kind
    assert f"VH has shape (8, {n_in})" in msg and f"(6, {n_in})" in msg
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # nothing was loaded


def test_a_checkpoint_of_another_model_is_refused_naming_the_keys(hidden8_run):
    from mobile_nn.app import build_parts
    from mobile_nn.scaling import Scaling

    payload = load_checkpoint(hidden8_run / "controller.pt")
    parts = build_parts(_compose(*SMOKE))
    model = parts.make_predictor(scaling=Scaling(**payload["metadata"]["scaling"]))
    with pytest.raises(CheckpointError) as ei:
        load_into(model, payload, hidden8_run / "controller.pt")
    msg = str(ei.value)
    assert "\n" not in msg and "missing" in msg and "VH" in msg and "unexpected" in msg and "'V'" in msg


# ---------------------------------------------------------------- 7. outputs never clobber
def test_runs_started_together_get_their_own_dirs(pair):
    assert len(pair) == 2 and pair[0] != pair[1]
    for d in pair:
        assert (d / "metrics.json").is_file() and (d / "config.yaml").is_file() and (d / ".hydra").is_dir()
        assert _metrics(d)["status"] == "ok"
        # each dir was written by its own process: its own Hydra config and TB event file
        assert len(list((d / "tb").glob("events.out.tfevents.*"))) == 1
    pids = {next((d / "tb").glob("events.out.tfevents.*")).name.split(".")[-2] for d in pair}
    assert len(pids) == 2, pids


# Parallel sweep jobs getting their own dirs: tests/test_sweeps.py::test_joblib_launcher.
