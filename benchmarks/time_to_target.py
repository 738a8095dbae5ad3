"""Time to target: wall time of ``python scripts/train.py`` (default config, identification
included, a fresh process) until the controller tracks the lemniscate with
tracking.mse <= 0.0031, against the NumPy reference's full paper recipe
(``numpy_ref.py --stage all --seed 0``), interleaved in one command.

    python benchmarks/time_to_target.py [--repeats 5] [--quick] [--out <json>]

Two variants of ours, both checked to actually reach the target (tracking.mse of the run):
  full   the default run as it is (500 controller epochs, keep_best)
  stop   the same plus ``+controller.stop_at_mse=0.0031`` (stops at the first epoch whose
         monitored closed-loop MSE is at the target; ``value`` is this one's ratio)
Each repeat runs ref, full, stop back to back (order rotated per repeat); medians of the
repeats. When the stop run's metrics.json records when the target was reached
(``controller.target_reached_unix``, time.time() at the first epoch whose monitored MSE
was <= stop_at_mse), ``value`` is the reach time (that minus time.time() taken just before
the process was launched, so start-up counts but not what runs after the target: final
evaluation, outputs, figures) over the reference's wall time; without it, the stop run's
end-to-end wall time (``value_end_to_end``, reported either way). --quick: experiment=smoke and a few reference epochs, one repeat (a smoke test of
this script, not a measurement).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, median, ref_cmd, run_timed, table, train_cmd, write_result  # noqa: E402

TARGET_MSE = 0.0031
TARGET_RATIO = 0.25
REACHED_KEYS = ("controller.target_reached_unix", "timing_s.target_reached_unix")


def _reached_unix(m: dict) -> float | None:
    for k in REACHED_KEYS:
        if isinstance(m.get(k), (int, float)):
            return float(m[k])
    return None


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    reps = 1 if a.quick else a.repeats
    extra = ["experiment=smoke", "figures=false"] if a.quick else []
    ref_args = ["--stage", "all", "--seed", "0"] + (
        ["--epochs-sp", "3", "--epochs-par", "1", "--epochs-ctrl", "1"] if a.quick else [])
    info = machine()
    raw = {"ref": [], "full": [], "stop": []}
    mse = {"full": [], "stop": []}
    epochs = {"full": [], "stop": []}
    reach = {"full": [], "stop": []}  # s from launch to the target (None: not recorded)
    with tempfile.TemporaryDirectory(prefix="ttt_") as tmp:
        for r in range(reps):
            order = ["ref", "full", "stop"]
            order = order[r % 3:] + order[:r % 3]
            for side in order:
                run = Path(tmp) / f"{side}_{r}"
                if side == "ref":
                    dt, _ = run_timed(ref_cmd(*ref_args, json_out=Path(tmp) / f"ref_{r}.json"))
                else:
                    ov = extra + ([f"+controller.stop_at_mse={TARGET_MSE}"] if side == "stop" else [])
                    launch = time.time()
                    dt, _ = run_timed(train_cmd(run, *ov))
                    m = json.loads((run / "metrics.json").read_text())
                    mse[side].append(m["tracking.mse"])
                    epochs[side].append(m["controller.epochs"])
                    t_reach = _reached_unix(m)
                    reach[side].append(None if t_reach is None else t_reach - launch)
                raw[side].append(dt)
    med = {k: median(v) for k, v in raw.items()}
    reached = {k: all(x <= TARGET_MSE for x in v) for k, v in mse.items()}
    ratio = {k: med[k] / med["ref"] for k in ("full", "stop")}
    have_reach = bool(reach["stop"]) and all(x is not None for x in reach["stop"])
    med_reach = median(reach["stop"]) if have_reach else None
    value = med_reach / med["ref"] if have_reach else ratio["stop"]
    res = {
        "value": value,
        "unit": ("ratio (our wall time from launch to the target / NumPy reference wall time)" if have_reach
                 else "ratio (our wall time / NumPy reference wall time)"),
        "value_source": "target_reached_unix" if have_reach else "end_to_end",
        "target": TARGET_RATIO, "meets": bool(value <= TARGET_RATIO and reached["stop"]),
        "value_end_to_end": ratio["stop"],
        "meets_end_to_end": bool(ratio["stop"] <= TARGET_RATIO and reached["stop"]),
        "value_full_run": ratio["full"],
        "meets_full_run": bool(ratio["full"] <= TARGET_RATIO and reached["full"]),
        "median_s": med, "raw_s": raw, "median_reach_s": med_reach, "raw_reach_s": reach,
        "tracking_mse": mse, "controller_epochs": epochs,
        "reached_target_mse": reached, "target_mse": TARGET_MSE, "repeats": reps, "quick": a.quick,
        "commands": {"ref": " ".join(["python", "numpy_ref.py", *ref_args]),
                     "full": " ".join(["python", "scripts/train.py", "progress=false", *extra]),
                     "stop": " ".join(["python", "scripts/train.py", "progress=false", *extra,
                                       f"+controller.stop_at_mse={TARGET_MSE}"])},
        "machine": info,
    }
    path = write_result("time_to_target", res, a.out)
    rows = [(k, f"{med[k]:.2f}", f"{ratio.get(k, 1.0):.3f}",
             "" if k == "ref" else f"{median(mse[k]):.3g}") for k in ("ref", "full", "stop")]
    if have_reach:
        rows.append(("stop, to target", f"{med_reach:.2f}", f"{value:.3f}", f"{median(mse['stop']):.3g}"))
    print(table(rows, ("side", "median wall s", "ratio vs ref", "tracking.mse")))
    print(f"value {res['value']:.3f} (target <= {TARGET_RATIO}) meets={res['meets']} -> {path}")
    return res


if __name__ == "__main__":
    main()
