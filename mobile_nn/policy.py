"""Trained controllers outside the trainer: load a run directory, step it, export it.

:func:`load_policy` rebuilds the controller and the predictor from the checkpoint metadata alone (no Hydra) and returns
a :class:`Policy`: ``reset(q0)``, then ``step(pose, t) -> (VR, VL)`` once per control sample; with ``adapt=True`` it
goes on adapting the controller online through the frozen predictor (the :class:`~mobile_nn.tracking.NeuralTracker`
rule). :func:`export` writes the fused controller ``(pose, q_ref1, q_ref2, u_prev) -> (VR, VL)`` and the predictor's
step for use without this package, as ``torch.export`` programs (:func:`export_pt2`, the default) or ONNX
(:func:`export_onnx`); ``scripts/export.py`` is its command line."""
from __future__ import annotations

import copy
import dataclasses
import io
import json
import logging
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import nn

from .checkpoint import atomic_write_bytes, load_checkpoint
from .checks import number
from .errors import CheckpointError
from .models import from_checkpoint
from .models.base import Controller, Predictor
from .robot import Unicycle
from .tracking import NeuralTracker
from .trajectories import TRAJECTORIES, Reference, Trajectory
from . import trajectories as _trajectories

__all__ = ["Policy", "load_policy", "load_models", "build_trajectory", "ControllerGraph",
           "export", "export_pt2", "export_onnx", "EXPORT_FORMATS", "INPUT_NAMES", "PREDICTOR_INPUT_NAMES"]

#: ``pt2`` (torch.export, the default), ``onnx`` (dynamo exporter)
EXPORT_FORMATS = ("pt2", "onnx")
#: inputs of the exported controller graph, in order
INPUT_NAMES = ("pose", "q_ref1", "q_ref2", "u_prev")
#: inputs and outputs of the exported predictor step
PREDICTOR_INPUT_NAMES = ("u", "q_in", "hco", "h")
PREDICTOR_OUTPUT_NAMES = ("q_next", "hco_next", "h_next")
#: bumped when the layout of exported files changes
EXPORT_VERSION = 1


# ---------------------------------------------------------------------------- building
def _load_model(path: Path, kind: str):
    """Checkpoint ``path``'s model, which must be of ``kind`` (the step API and exporters use the Elman state)."""
    payload = load_checkpoint(path)
    got = (payload.get("metadata") or {}).get("kind")
    if got != kind:
        raise CheckpointError(f"{path}: {path.stem} kind {got!r} is not supported (known: {kind})")
    return from_checkpoint(payload, path).eval()


def _read_config(run_dir: Path) -> dict:
    path = next((p for p in (run_dir / "config.yaml", run_dir / ".hydra" / "config.yaml") if p.is_file()), None)
    if path is None:
        raise CheckpointError(f"{run_dir} has no config.yaml (is it a run directory of scripts/train.py?)")
    try:
        cfg = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"cannot read {path}: {first}") from None
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{path} is not a config mapping")
    return cfg


def _robot_from_config(cfg: dict, run_dir: Path) -> Unicycle:
    r = cfg.get("robot")
    if not isinstance(r, dict) or "Ts" not in r:
        raise CheckpointError(f"{run_dir}/config.yaml has no robot.Ts")
    try:
        return Unicycle(L=float(r.get("L", 0.306)), Ts=float(r["Ts"]))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{run_dir}/config.yaml: {e}") from None


def load_models(run_dir: str | Path, need_predictor: bool = False):
    """``(controller, predictor or None, config dict)`` of a run directory."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"run directory not found: {run_dir}")
    controller, predictor = _load_model(run_dir / "controller.pt", "mlp"), None
    if (run_dir / "predictor.pt").is_file() or need_predictor:
        predictor = _load_model(run_dir / "predictor.pt", "elman")
        if predictor.scaling != controller.scaling:
            raise CheckpointError(f"{run_dir}: controller.pt and predictor.pt have different scalings "
                                  "(they come from different runs)")
    return controller, predictor, _read_config(run_dir)


def build_trajectory(spec) -> Trajectory:
    """A trajectory from a registry name, a config section or a trajectory object.

    A config section (a run's ``trajectory``) names a class of the registry (:mod:`mobile_nn.trajectories`; nothing
    else is imported) by its path in ``_target_`` or by its registry name in ``name``; the other keys are its
    parameters."""
    if isinstance(spec, Trajectory):
        return spec
    if isinstance(spec, str):
        spec = {"name": spec}
    if not isinstance(spec, dict):
        raise ValueError(f"trajectory must be a name, a config mapping or a Trajectory, got {type(spec).__name__}")
    params = {k: v for k, v in spec.items() if not str(k).startswith("_")}
    target = spec.get("_target_")
    if target is not None:
        by_path = {f"{c.__module__}.{c.__qualname__}": n for n, c in TRAJECTORIES.items()}
        if target not in by_path:
            raise ValueError(f"trajectory class {target!r} is not in the registry "
                             f"({', '.join(_trajectories.names())}); pass trajectory= to load_policy")
        return _trajectories.get(by_path[target], **params)
    name = params.pop("name", None)
    if name is None:
        raise ValueError("a trajectory mapping needs '_target_' (a class path) or 'name' (a registry name)")
    return _trajectories.get(name, **params)


# ---------------------------------------------------------------------------- the policy
class Policy:
    """A trained controller stepped one control sample at a time, on a robot or in a sim.

    Sample k of the reference is ``round(t / Ts)``; at sample k the controller sees the measured pose q(k), the
    reference poses q_r(k+1), q_r(k+2) and its own previous command, and returns the wheel speeds (VR, VL) in m/s to
    hold until the next sample.

    Args:
        controller: a trained controller (features + forward).
        predictor: the frozen predictor (needed for ``adapt=True`` only).
        Ts: control sample time in seconds (the one the controller was trained at).
        trajectory: a :class:`~mobile_nn.trajectories.Trajectory`, a registry name, a config mapping, or a fixed
            :class:`~mobile_nn.trajectories.Reference`. A trajectory is sampled as far ahead as ``t`` asks; a
            Reference ends where it ends.
        L: wheel base in metres (informational; kept for exports and simulation).
        adapt, adapt_lr, adapt_optimizer, frame, adapt_error, adapt_delay: online adaptation, as in
            :class:`~mobile_nn.tracking.NeuralTracker` (``adapt_error=None``: its default)."""

    def __init__(self, controller: Controller, predictor: Predictor | None = None, *, Ts: float,
                 trajectory=None, L: float = 0.306, adapt: bool = False, adapt_lr: float = 0.01,
                 adapt_optimizer: str = "sgd", frame: str = "exact", adapt_error: str | None = None,
                 adapt_delay: int = 0):
        self.controller, self.predictor = controller, predictor
        self.Ts, self.L = number("Ts", Ts, 0, strict=True), float(L)
        self.dtype = next(controller.parameters()).dtype
        if isinstance(trajectory, Reference):
            if abs(trajectory.Ts - self.Ts) > 1e-12 * max(1.0, self.Ts):
                raise ValueError(f"the reference is sampled at Ts={trajectory.Ts}, the controller at Ts={self.Ts}")
            self.trajectory = None
            self._ref = dataclasses.replace(trajectory, **{k: getattr(trajectory, k).to(self.dtype)
                                                           for k in ("q_ext", "v", "omega")})
        else:
            self.trajectory = build_trajectory("lemniscate" if trajectory is None else trajectory)
            self._ref = self.trajectory.reference(max(1, int(round(self.trajectory.period / self.Ts))), self.Ts,
                                                  dtype=self.dtype)
        self.adapt = bool(adapt)
        extra = {} if adapt_error is None else {"adapt_error": adapt_error}
        self.tracker = NeuralTracker(controller, predictor, adapt=self.adapt, adapt_lr=adapt_lr,
                                     adapt_optimizer=adapt_optimizer, frame=frame, adapt_delay=adapt_delay, **extra)
        self._batch: tuple[int, ...] | None = None
        self._last: tuple[int, torch.Tensor] | None = None

    # ------------------------------------------------------------------ properties
    @property
    def reference(self) -> Reference:
        """The sampled reference (grows as later times are asked for)."""
        return self._ref

    @property
    def start_pose(self) -> list[float]:
        """Where the run's robot started: the trajectory's ``start_pose()``."""
        return self._ref.q[0].tolist() if self.trajectory is None else self.trajectory.start_pose()

    @property
    def u_prev(self) -> torch.Tensor | None:
        """The last command (the controller's u(k-1) input at the next step)."""
        return getattr(self.tracker, "u_prev", None)

    @property
    def state(self):
        """The predictor's context state (carried from step to step while adapting)."""
        return getattr(self.tracker, "state", None)

    @property
    def k(self) -> int | None:
        """The sample of the last step (None before the first)."""
        return None if self._last is None else self._last[0]

    def sample(self, t: float) -> int:
        """k = round(t / Ts), checked."""
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"t must be a number of seconds, got {t!r}") from None
        if not math.isfinite(t) or t < -0.5 * self.Ts:
            raise ValueError(f"t must be a finite time >= 0 s, got {t!r}")
        return int(round(t / self.Ts))

    # ------------------------------------------------------------------ stepping
    def reset(self, q0=None) -> None:
        """Start a run: from ``q0`` (3,) for one robot or (B, 3) for a batch (default: the trajectory's start pose).
        Clears the previous control and the predictor's state and, when adapting, restores the trained weights."""
        q = self._pose(self.start_pose if q0 is None else q0, "q0")
        self.tracker.reset(q, self._ref)
        self._batch = tuple(q.shape[:-1])
        self._last = None

    def step(self, pose, t: float) -> tuple[float, float]:
        """Wheel speeds (VR, VL) in m/s for one robot at measured ``pose`` (x, y, theta) and time ``t`` (s) since the
        start of the reference."""
        u = self._step(self._pose(pose, "pose", (1,)), t)
        return float(u[0]), float(u[1])

    def step_batch(self, poses, t: float):
        """(B, 2) wheel speeds for (B, 3) poses at one time ``t``; a tensor in gives a tensor out (in its dtype),
        anything else an ndarray."""
        u = self._step(self._pose(poses, "poses", (2,)), t)
        if isinstance(poses, torch.Tensor):  # a copy: u is also the next step's u_prev
            return u.to(poses.dtype if poses.is_floating_point() else self.dtype, copy=True)
        return u.numpy().copy()

    def _pose(self, x, what: str, dims=(1, 2)) -> torch.Tensor:
        """A finite copy of ``x`` (the caller may reuse its buffer; the policy keeps the last pose) of shape (3,)
        (``dims`` (1,)), (B, 3) (``dims`` (2,)) or either."""
        try:
            q = (x.detach().to(self.dtype, copy=True) if isinstance(x, torch.Tensor)
                 else torch.tensor(x, dtype=self.dtype))
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{what} must be numbers, got {type(x).__name__}") from None
        if q.dim() not in dims or q.shape[-1] != 3:
            shapes = " or ".join(("(3,)", "(B, 3)")[d - 1] for d in dims)
            hint = {(1,): "; use step_batch for a batch", (2,): "; use step for one robot"}.get(dims, "")
            raise ValueError(f"{what} must have shape {shapes} (x, y, theta), got {tuple(q.shape)}{hint}")
        if not bool(torch.isfinite(q).all()):
            raise ValueError(f"{what} must be finite, got {q.tolist()}")
        return q

    def _step(self, q: torch.Tensor, t: float) -> torch.Tensor:
        k = self.sample(t)
        batch = tuple(q.shape[:-1])
        if self._batch is None:
            self.reset(q)
        elif batch != self._batch:
            raise ValueError(f"reset() was for a batch of shape {self._batch}, this step has {batch}; "
                             "call reset with the new poses first")
        self._cover(k + 2)
        if self.adapt and self._last is not None:  # learn from the last step, now that q shows where it led
            self.tracker.observe(*self._last, self.tracker.u_prev, q, self._ref)
        u = self.tracker.act(k, q, self._ref)
        self._last = (k, q)
        return u

    def _cover(self, k: int) -> None:
        """Make the reference hold sample k (sampling a longer one from the trajectory)."""
        if k < self._ref.q_ext.shape[0]:
            return
        if self.trajectory is None:
            raise ValueError(f"t={(k - 2) * self.Ts:g} s is past the end of the given reference "
                             f"({self._ref.n_steps * self.Ts:g} s); pass a trajectory to follow it for longer")
        n = self._ref.n_steps
        while n + 8 < k + 1:  # reference() adds 8 samples of lookahead
            n *= 2
        self._ref = self.trajectory.reference(n, self.Ts, dtype=self.dtype)

    def __repr__(self):
        traj = self.trajectory.name if self.trajectory is not None else "reference"
        return (f"Policy(controller={self.controller.metadata().get('name')}, trajectory={traj}, "
                f"Ts={self.Ts}, adapt={self.adapt})")


def load_policy(run_dir: str | Path, adapt: bool = False, adapt_lr: float | None = None, *,
                trajectory=None, adapt_optimizer: str | None = None, adapt_error: str | None = None,
                frame: str | None = None, adapt_delay: int | None = None) -> Policy:
    """A :class:`Policy` from a run directory of ``scripts/train.py``.

    Args:
        run_dir: holds controller.pt, predictor.pt and config.yaml.
        adapt: keep adapting the controller online through the frozen predictor.
        adapt_lr, adapt_optimizer, adapt_error, frame, adapt_delay: the online rule; each defaults to the run's
            ``controller.<key>`` in config.yaml, else 0.01, ``sgd``, the :class:`~mobile_nn.tracking.NeuralTracker`
            default, ``exact`` and 0.
        trajectory: what to follow instead of the run's own trajectory: a Trajectory, a registry name, a config
            mapping, or a fixed Reference.
    Raises:
        CheckpointError: missing run directory, files, or checkpoints that do not fit.
        ValueError: bad arguments, or a trajectory that cannot be rebuilt."""
    run_dir = Path(run_dir)
    controller, predictor, cfg = load_models(run_dir, need_predictor=bool(adapt))
    robot = _robot_from_config(cfg, run_dir)
    trajectory = cfg.get("trajectory") if trajectory is None else trajectory
    if trajectory is None:
        raise CheckpointError(f"{run_dir}/config.yaml has no trajectory section; pass trajectory=")
    ccfg = cfg.get("controller") if isinstance(cfg.get("controller"), dict) else {}
    pick = lambda given, key, default: given if given is not None else ccfg.get(key, default)
    return Policy(controller, predictor, Ts=robot.Ts, L=robot.L, trajectory=trajectory, adapt=adapt,
                  adapt_lr=pick(adapt_lr, "adapt_lr", 0.01),
                  adapt_optimizer=pick(adapt_optimizer, "adapt_optimizer", "sgd"),
                  adapt_error=pick(adapt_error, "adapt_error", None), frame=pick(frame, "frame", "exact"),
                  adapt_delay=pick(adapt_delay, "adapt_delay", 0))


# ---------------------------------------------------------------------------- export
class ControllerGraph(nn.Module):
    """Features and MLP fused: ``forward(pose, q_ref1, q_ref2, u_prev) -> (B, 2)`` wheel speeds (m/s);
    ``predict(u, q_in, hco, h) -> (q_next, hco_next, h_next)`` is one step of the Elman predictor (state starts at
    zeros (B, hidden))."""

    def __init__(self, controller: Controller, predictor: Predictor | None = None):
        super().__init__()
        self.controller, self.predictor = controller, predictor

    def forward(self, pose, q_ref1, q_ref2, u_prev):
        c = self.controller
        return c(c.features(pose, q_ref1, q_ref2, u_prev))

    def predict(self, u, q_in, hco, h):
        q_next, (hco_next, h_next) = self.predictor.step(u, q_in, (hco, h))
        return q_next, hco_next, h_next


class _PredictorStep(ControllerGraph):
    """:meth:`ControllerGraph.predict` as ``forward`` (the exporters take one method), holding only the predictor."""

    forward = ControllerGraph.predict


def _examples(graph: ControllerGraph, batch: int, seed: int = 0):
    dtype = next(graph.controller.parameters()).dtype
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=dtype)
    ctrl = (r(batch, 3), r(batch, 3), r(batch, 3), r(batch, 2))
    pred = None
    if graph.predictor is not None:
        H = graph.predictor.hidden
        pred = (r(batch, 2), r(batch, 3), r(batch, H), torch.tanh(r(batch, H)))
    return ctrl, pred


def _dynamic_batch(args) -> tuple:
    """``dynamic_shapes`` making dimension 0 of every input one shared batch size."""
    batch = torch.export.Dim("batch")
    return tuple({0: batch} for _ in args)


def export_metadata(policy: Policy, graph: ControllerGraph, fmt: str) -> dict[str, Any]:
    """What a consumer of an exported file needs besides the graph."""
    dtype = str(next(graph.controller.parameters()).dtype).replace("torch.", "")
    t = policy.trajectory  # described as {"name": registry name, **parameters}; None for a fixed Reference
    trajectory = None if t is None else json.loads(json.dumps({"name": t.name, **dataclasses.asdict(t)}, default=str))
    md = {"format": fmt, "export_version": EXPORT_VERSION, "dtype": dtype, "Ts": policy.Ts, "L": policy.L,
          "inputs": list(INPUT_NAMES), "outputs": ["u"], "controller": graph.controller.metadata(),
          "controller_inputs_meaning": {"pose": "(B,3) measured x, y, theta at sample k",
                                        "q_ref1": "(B,3) reference pose at k+1", "q_ref2": "(B,3) at k+2",
                                        "u_prev": "(B,2) last command VR, VL (zeros at k=0)",
                                        "u": "(B,2) wheel speeds VR, VL in m/s"}, "trajectory": trajectory}
    if graph.predictor is not None:
        md.update(predictor=graph.predictor.metadata(), predictor_inputs=list(PREDICTOR_INPUT_NAMES),
                  predictor_outputs=list(PREDICTOR_OUTPUT_NAMES))
    return md


def _check_graph(run, graph: ControllerGraph, what: str) -> None:
    """Compare the exported programs (``run(method, args)`` -> their outputs, a list) with the eager graph on fresh
    inputs of another batch size."""
    tol = 1e-9 if next(graph.controller.parameters()).dtype == torch.float64 else 1e-4
    for method, part, args in zip(("forward", "predict"), ("controller", "predictor"), _examples(graph, 5, seed=1)):
        if args is not None:
            with torch.no_grad():
                want = getattr(graph, method)(*args)
            want = [want] if isinstance(want, torch.Tensor) else want
            err = max(float(np.abs(np.asarray(a) - b.numpy()).max()) for a, b in zip(run(method, args), want))
            if not err <= tol:
                raise RuntimeError(f"exported {what} {part} differs from the PyTorch one by {err:.3g}")


def _export(policy: Policy, path, dtype, predictor: bool, fmt: str, build, load) -> list[Path]:
    """What every format shares: the controller goes to ``path`` and, if there is a predictor, its step to
    ``<stem>.predictor.<fmt>`` beside it. ``build(module, example args, input names, output names, metadata) -> bytes``
    makes each program, ``load(blobs) -> run(method, args)`` (None: no runtime to check with) runs them to compare
    with PyTorch, then they are written."""
    def frozen(m):  # a copy in the export dtype (default: the policy's)
        return None if m is None else copy.deepcopy(m).to(dtype or policy.dtype).eval().requires_grad_(False)

    graph = ControllerGraph(frozen(policy.controller), frozen(policy.predictor) if predictor else None).eval()
    ctrl, pred = _examples(graph, 2)
    path = Path(path)
    md = export_metadata(policy, graph, fmt)
    # each program holds only the weights it uses (torch.export keeps unused ones too)
    jobs = [(path, ControllerGraph(graph.controller).eval(), ctrl, list(INPUT_NAMES), ["u"])]
    if pred is not None:
        ppath = path.with_name(f"{path.stem}.predictor.{fmt}")
        md["predictor_file"] = ppath.name
        jobs.append((ppath, _PredictorStep(None, graph.predictor).eval(), pred, list(PREDICTOR_INPUT_NAMES),
                     list(PREDICTOR_OUTPUT_NAMES)))
    blobs = [(out, build(module, args, ins, outs, md)) for out, module, args, ins, outs in jobs]
    run = load([blob for _, blob in blobs])
    if run is not None:
        _check_graph(run, graph, fmt)
    for out, blob in blobs:
        atomic_write_bytes(out, blob)
    return [out for out, _ in blobs]


def export_pt2(policy: Policy, path: str | Path, dtype: torch.dtype | None = None,
               predictor: bool = True) -> list[Path]:
    """``torch.export`` programs saved with ``torch.export.save`` (the default format).

    One program per file (torch.export takes one method): ``path`` holds the fused controller ``(pose, q_ref1, q_ref2,
    u_prev) -> u``; ``<stem>.predictor.pt2`` beside it (if the run has a predictor and ``predictor`` is true) the
    predictor step ``(u, q_in, hco, h) -> (q_next, hco_next, h_next)``. Inputs are (B, n), B dynamic. Both carry the
    export metadata as the extra file ``mobile_nn.json``::

        extra = {"mobile_nn.json": ""}
        controller = torch.export.load("policy.pt2", extra_files=extra).module()
        metadata = json.loads(extra["mobile_nn.json"])  # "predictor_file": the step's file

    Returns:
        The files written (after checking that they load and agree with PyTorch)."""
    def build(module, args, _ins, _outs, md):
        buf = io.BytesIO()
        with torch.no_grad(), warnings.catch_warnings(action="ignore"):  # torch's own FutureWarnings from export/save
            ep = torch.export.export(module, args, dynamic_shapes=_dynamic_batch(args))
            torch.export.save(ep, buf, extra_files={"mobile_nn.json": json.dumps(md, indent=1)})
        return buf.getvalue()

    def load(blobs):  # the bytes that will be written
        with warnings.catch_warnings(action="ignore"):
            loaded = dict(zip(("forward", "predict"), [torch.export.load(io.BytesIO(b)).module() for b in blobs]))

        def run(method, args):
            with torch.no_grad():
                out = loaded[method](*args)
            return [o.numpy() for o in ((out,) if isinstance(out, torch.Tensor) else out)]

        return run

    return _export(policy, path, dtype, predictor, "pt2", build, load)


def _onnx_translations() -> dict:
    """ONNX translations overriding the exporter's: torchlib's ``aten::scalar_tensor`` (which the exporter wraps
    Python scalars in) makes a float32 constant and casts it, so float64 graphs would see the 2 pi of the angle wrap
    rounded to float32 (~1e-7 rad off per turn); this one makes the constant in its own dtype."""
    import onnx_ir as ir
    from onnxscript import opset18 as op

    def scalar_tensor(s: float, dtype: int = 1, layout: str = "", device: str = "", pin_memory: bool = False):
        return op.Constant(value=ir.tensor(s, dtype=ir.DataType(1 if dtype == -1 else dtype)))

    return {torch.ops.aten.scalar_tensor.default: scalar_tensor}


def export_onnx(policy: Policy, path: str | Path, dtype: torch.dtype | None = None,
                predictor: bool = True, opset: int = 18) -> list[Path]:
    """ONNX through the dynamo-based exporter (``torch.onnx.export(..., dynamo=True)``).

    Two files (default opset 18, the exporter's lowest native one): ``path`` holds the fused controller (inputs pose,
    q_ref1, q_ref2, u_prev; output u), ``<stem>.predictor.onnx`` beside it the predictor step (inputs u, q_in, hco, h;
    outputs q_next, hco_next, h_next), if the run has one and ``predictor`` is true. The batch axis is dynamic; export
    metadata is in each model's ``metadata_props["mobile_nn"]`` (JSON). With onnxruntime installed the files are run
    and compared with PyTorch before they are written."""
    try:
        import onnx
        import onnxscript  # noqa: F401  (the dynamo exporter's translation library)
    except ImportError:
        raise ImportError("ONNX export needs the onnx and onnxscript packages: "
                          "pip install 'mobile-nn[onnx]' onnxscript") from None
    translations = _onnx_translations()

    def build(module, args, ins, outs, md):
        with torch.no_grad(), warnings.catch_warnings(action="ignore"):
            model = torch.onnx.export(module, args, dynamo=True, opset_version=opset, input_names=ins,
                                      output_names=outs, dynamic_shapes=_dynamic_batch(args),
                                      custom_translation_table=translations, verbose=False).model_proto
        model.producer_name = "mobile-nn"
        entry = model.metadata_props.add()
        entry.key, entry.value = "mobile_nn", json.dumps(md)
        onnx.checker.check_model(model)
        return model.SerializeToString()

    def load(blobs):
        try:
            import onnxruntime as ort
        except ImportError:
            return None
        sessions = {m: ort.InferenceSession(b, providers=["CPUExecutionProvider"])
                    for m, b in zip(("forward", "predict"), blobs)}

        def run(method, args):
            s = sessions[method]
            return s.run(None, {i.name: a.numpy() for i, a in zip(s.get_inputs(), args)})

        return run

    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)  # the exporter logs a warning per missing torchvision op
    try:
        return _export(policy, path, dtype, predictor, "onnx", build, load)
    finally:
        log.setLevel(level)


_EXPORTERS = {"pt2": export_pt2, "onnx": export_onnx}


def export(policy: Policy, path: str | Path, fmt: str = "pt2", dtype: str | None = None,
           predictor: bool = True) -> list[Path]:
    """Export in ``fmt`` (one of :data:`EXPORT_FORMATS`); returns the files written."""
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"format must be one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    dtypes = {"float64": torch.float64, "float32": torch.float32, None: None}
    if dtype not in dtypes:
        raise ValueError(f"dtype must be float64 or float32, got {dtype!r}")
    return _EXPORTERS[fmt](policy, path, dtype=dtypes[dtype], predictor=predictor)
