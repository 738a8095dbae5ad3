"""Same recipe: the paper's per-pattern / per-step gradient descent (``experiment=paper``),
time per epoch of each stage, ours against the NumPy reference doing the same epochs.

    python benchmarks/same_recipe.py [--epochs 20] [--repeats 5] [--quick] [--out <json>]

Ours: ``scripts/train.py experiment=paper identification.series_parallel.epochs=E
identification.parallel.epochs=E controller.epochs=E figures=false`` and the per-stage
``timing_s.<stage>`` / E of its metrics.json. Reference: ``numpy_ref.py --stage all
--seed 0 --epochs-sp E --epochs-par E --epochs-ctrl E`` and its ``stages.<stage>.s_per_epoch``.
Both in-process stage timings (process start and excitation excluded), the commands
interleaved per repeat; per-stage medians. Target: ratio <= 1 for every stage.

Ours is run with E and with 2E epochs and the per-epoch time is the difference over E: a
stage's one-off costs (the first torch.optim use imports torch._dynamo, ~1 s, and lands
in whichever stage comes first) are not per-epoch costs; ``ours_including_one_off`` keeps
the plain stage time / E beside it.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, median, ref_cmd, run_timed, table, train_cmd, write_result  # noqa: E402

STAGES = {"series_parallel": "series_parallel", "parallel": "parallel", "controller": "controller"}
TARGET = 1.0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    E = 2 if a.quick else a.epochs
    reps = 1 if a.quick else a.repeats
    ours_ov = ["experiment=paper", f"identification.series_parallel.epochs={E}",
               f"identification.parallel.epochs={E}", f"controller.epochs={E}", "figures=false"]
    ref_args = ["--stage", "all", "--seed", "0", "--epochs-sp", str(E), "--epochs-par", str(E),
                "--epochs-ctrl", str(E)]
    info = machine()
    raw = {"ours": {s: [] for s in STAGES}, "ours_including_one_off": {s: [] for s in STAGES},
           "ref": {s: [] for s in STAGES}}
    with tempfile.TemporaryDirectory(prefix="same_recipe_") as tmp:
        for r in range(reps):
            for side in (("ours", "ref") if r % 2 == 0 else ("ref", "ours")):
                if side == "ours":
                    t = {}
                    for mult in (1, 2):
                        run = Path(tmp) / f"ours_{r}_{mult}"
                        ov = [o.replace(f"epochs={E}", f"epochs={mult * E}") for o in ours_ov]
                        run_timed(train_cmd(run, *ov))
                        t[mult] = json.loads((run / "metrics.json").read_text())
                    for s in STAGES:
                        raw["ours"][s].append((t[2][f"timing_s.{s}"] - t[1][f"timing_s.{s}"]) / E)
                        raw["ours_including_one_off"][s].append(t[1][f"timing_s.{s}"] / E)
                else:
                    js = Path(tmp) / f"ref_{r}.json"
                    run_timed(ref_cmd(*ref_args, json_out=js))
                    d = json.loads(js.read_text())
                    for s, key in STAGES.items():
                        raw["ref"][s].append(d["stages"][key]["s_per_epoch"])
    med = {side: {s: median(v) for s, v in d.items()} for side, d in raw.items()}
    ratio = {s: med["ours"][s] / med["ref"][s] for s in STAGES}
    res = {
        "value": max(ratio.values()), "unit": "worst per-stage ratio (our s/epoch / NumPy s/epoch)",
        "target": TARGET, "meets": bool(all(v <= TARGET for v in ratio.values())),
        "ratio": ratio, "ratio_including_one_off": {s: med["ours_including_one_off"][s] / med["ref"][s]
                                                    for s in STAGES},
        "meets_per_stage": {s: bool(v <= TARGET) for s, v in ratio.items()},
        "median_s_per_epoch": med, "raw_s_per_epoch": raw, "epochs": E, "repeats": reps,
        "quick": a.quick,
        "commands": {"ours": " ".join(["python", "scripts/train.py", "progress=false", *ours_ov]),
                     "ref": " ".join(["python", "numpy_ref.py", *ref_args])},
        "machine": info,
    }
    path = write_result("same_recipe", res, a.out)
    print(table([(s, f"{med['ours'][s] * 1e3:.2f}", f"{med['ours_including_one_off'][s] * 1e3:.2f}",
                  f"{med['ref'][s] * 1e3:.2f}", f"{ratio[s]:.2f}") for s in STAGES],
                ("stage", "ours ms/epoch", "ours incl. one-off", "numpy ms/epoch", "ratio")))
    print(f"value {res['value']:.2f} (target <= {TARGET}) meets={res['meets']} -> {path}")
    return res


if __name__ == "__main__":
    main()
