"""Compiled kernels for the paper's per-pattern recipe (``experiment=paper``).

The per-pattern and per-step rules update the weights after every one of thousands of
patterns, each a handful of operations on 3-11-element vectors: in torch every operation
costs microseconds of dispatch, so that recipe is bound by the interpreter, not the
arithmetic. ``csrc/paper_sgd.c`` writes the same two rules out in C; this module compiles
it once with the machine's C compiler (``cc``, or ``$CC``) into a cache directory and
loads it with ctypes. Without a compiler, or with ``kernels=torch``, the TorchScript
versions run instead (same rules; ``tests/test_ckernels.py`` checks the two agree).

The cache is ``$MOBILE_NN_CACHE`` or ``~/.cache/mobile_nn``; the library's file name
carries a hash of the source, and it is written to a temporary name and renamed, so
concurrent processes never load a half-written file.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch

__all__ = ["MODES", "set_mode", "get", "elman_sgd_epoch", "mlp_online_epoch"]

MODES = ("auto", "c", "torch")
SOURCE = Path(__file__).resolve().parent / "csrc" / "paper_sgd.c"
_mode = "auto"
_lib = None
_failed: str | None = None


def set_mode(mode: str) -> None:
    """``auto``: the C kernels when they can be built, else TorchScript; ``c``: the C
    kernels or an error; ``torch``: TorchScript only."""
    global _mode
    if mode not in MODES:
        raise ValueError(f"kernels must be one of {list(MODES)}, got {mode!r}")
    _mode = mode


def _cache_dir() -> Path:
    return Path(os.environ.get("MOBILE_NN_CACHE") or Path.home() / ".cache" / "mobile_nn")


def _build() -> ctypes.CDLL:
    src = SOURCE.read_bytes()
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("no C compiler (cc/gcc) on PATH")
    tag = hashlib.sha256(src + cc.encode()).hexdigest()[:16]
    out = _cache_dir() / f"paper_sgd_{tag}.so"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
        os.close(fd)
        try:
            proc = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-std=c99", "-o", tmp, str(SOURCE), "-lm"],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"{cc} failed: {proc.stderr.strip()[:300]}")
            os.replace(tmp, out)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    lib = ctypes.CDLL(str(out))
    P, I, D = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    lib.elman_sgd_epoch.restype = I
    lib.elman_sgd_epoch.argtypes = [I, I, I, P, P, P, P, P, P, P, P, P, D, D, P, P, P, D, I, P]
    lib.mlp_online_epoch.restype = I
    lib.mlp_online_epoch.argtypes = [I, I, I, I, P, P, P, P, P, P, P, D, D, P, P, P, P, P, P, P, P, P, P, P, D, I,
                                     D, D, P, P]
    return lib


def get():
    """The loaded library, or None (``kernels=torch``, or it could not be built in auto
    mode, with one warning saying why)."""
    global _lib, _failed
    if _mode == "torch":
        return None
    if _lib is None and _failed is None:
        try:
            _lib = _build()
        except (OSError, RuntimeError) as e:
            _failed = str(e)
            if _mode == "auto":
                warnings.warn(f"compiled kernels unavailable ({_failed}); using TorchScript", RuntimeWarning)
    if _lib is None and _mode == "c":
        raise RuntimeError(f"kernels=c: the C kernels could not be built: {_failed}")
    return _lib


def _ok(*ts: torch.Tensor) -> bool:
    return all(t.dtype == torch.float64 and t.device.type == "cpu" and t.is_contiguous() for t in ts)


def _p(t: torch.Tensor):
    return ctypes.c_void_p(t.data_ptr())


def elman_sgd_epoch(u, q, VH, VC, Vb, W, Wb, alpha, beta, u_c, u_s, q_c, q_s, d_scale, lr: float,
                    parallel: bool):
    """The C version of ``models.elman._sgd_epoch`` (weights updated in place), or None
    when the kernels are off or the tensors are not contiguous float64."""
    lib = get()
    ws = (VH, VC, Vb, W, Wb)
    if lib is None or not _ok(u, q, *ws, alpha, beta, q_c, q_s, d_scale):
        return None
    S, T, _ = u.shape
    sq = ctypes.c_double(0.0)
    with torch.no_grad():
        finite = lib.elman_sgd_epoch(S, T, VC.shape[0], _p(u), _p(q), *map(_p, ws), _p(alpha), _p(beta),
                                     float(u_c), float(u_s), _p(q_c), _p(q_s), _p(d_scale), float(lr), int(parallel),
                                     ctypes.byref(sq))
    return sq.value, bool(finite)


def mlp_online_epoch(q0, qr1, dr, V, Vb, W, Wb, u_c, u_s, d_scale2, VH, VC, PVb, PW, PWb, alpha, beta, q_c, q_s,
                     d_scale, lr: float, literal: bool, Ts: float, L: float):
    """The C version of ``control._online_epoch_sgd``, or None (see :func:`elman_sgd_epoch`)."""
    lib = get()
    ws = (V, Vb, W, Wb)
    ins = (q0, qr1, dr, d_scale2, VH, VC, PVb, PW, PWb, alpha, beta, q_c, q_s, d_scale)
    if lib is None or not _ok(*ws, *ins):
        return None
    sq, msq = ctypes.c_double(0.0), ctypes.c_double(0.0)
    with torch.no_grad():
        finite = lib.mlp_online_epoch(q0.shape[0], qr1.shape[0], V.shape[0], VC.shape[0], _p(q0), _p(qr1), _p(dr),
                                      *map(_p, ws), float(u_c), float(u_s), _p(d_scale2), _p(VH), _p(VC), _p(PVb),
                                      _p(PW), _p(PWb), _p(alpha), _p(beta), _p(q_c), _p(q_s), _p(d_scale),
                                      float(lr), int(literal), float(Ts), float(L), ctypes.byref(sq),
                                      ctypes.byref(msq))
    return sq.value, msq.value, bool(finite)
