"""Export a trained run's controller (and predictor) for use without this package.

    python scripts/export.py run=<run dir> [format=pt2|onnx] [out=<file>]
                             [dtype=float64|float32] [predictor=true|false]

pt2 (default): torch.export programs saved with torch.export.save; ``out`` holds the
controller ``(pose, q_ref1, q_ref2, u_prev) -> (B, 2)`` wheel speeds and
``<stem>.predictor.pt2`` the predictor step ``(u, q_in, hco, h) -> (q_next, hco, h)``, each
with the metadata as the extra file mobile_nn.json (``torch.export.load(out).module()``).
onnx (dynamo exporter, opset 18): the same two programs as ``out`` and ``<stem>.predictor.onnx``.
Default out: <run>/policy.pt2, <run>/controller.onnx or <run>/policy_ts.pt.
Exit codes: 0 ok, 2 bad arguments, 3 a missing or unusable run/checkpoint.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

KEYS = ("run", "format", "out", "dtype", "predictor")
#: format -> default file name in the run directory (in mobile_nn.policy.EXPORT_FORMATS order)
DEFAULT_OUT = {"pt2": "policy.pt2", "onnx": "controller.onnx"}
BOOLS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


class UsageError(ValueError):
    pass


def parse(argv):
    args = {}
    for a in argv:
        key, eq, val = a.partition("=")
        if not eq or not key:
            raise UsageError(f"arguments are key=value ({', '.join(KEYS)}), got {a!r}")
        if key not in KEYS:
            raise UsageError(f"unknown argument {key!r}; known: {', '.join(KEYS)}")
        if key in args:
            raise UsageError(f"{key}= given twice")
        args[key] = val
    if not args.get("run"):
        raise UsageError("run=<run dir> is required")
    fmt = args.setdefault("format", "pt2")
    if fmt not in DEFAULT_OUT:
        raise UsageError(f"format={fmt!r}: choose one of {', '.join(DEFAULT_OUT)}")
    if args.get("dtype") not in (None, "float64", "float32"):
        raise UsageError(f"dtype={args['dtype']!r}: choose float64 or float32")
    pred = args.get("predictor", "true").lower()
    if pred not in BOOLS:
        raise UsageError(f"predictor={args['predictor']!r}: must be true or false")
    args["predictor"] = BOOLS[pred]
    if not args.get("out"):
        args["out"] = str(Path(args["run"]) / DEFAULT_OUT[fmt])
    return args


def main(argv) -> int:
    if any(a in ("-h", "--help", "help") for a in argv):
        print(__doc__.strip())
        return 0
    try:
        args = parse(argv)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from mobile_nn.errors import CheckpointError
    from mobile_nn.policy import export, load_policy

    try:
        policy = load_policy(args["run"])
        files = export(policy, args["out"], args["format"], dtype=args.get("dtype"), predictor=args["predictor"])
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except (ValueError, ImportError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for f in files:
        print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
