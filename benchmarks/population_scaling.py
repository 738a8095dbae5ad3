"""Population scaling: wall time of ``scripts/train.py population=N`` against
``population=1`` (fresh processes, interleaved), target ratio <= 4 for N = 64.

    python benchmarks/population_scaling.py [--population 64] [--experiment smoke]
                                            [--repeats 5] [--threads 1] [--quick] [--out <json>]

Both sides run ``experiment=<experiment> figures=false progress=false``; ``--experiment
default`` uses the default config (64 full runs: ~10+ minutes per repeat on 2 cores).
Also checks that the population's member 0 has the population=1 run's tracking.mse.
``--threads N``: the population side runs with ``threads=N`` (its stacked tensors are big
enough for torch's intra-op threads; a single run's are not, so population=1 keeps 1).
--quick: population=2, one repeat.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, median, run_timed, table, train_cmd, write_result  # noqa: E402

TARGET = 4.0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", type=int, default=64)
    ap.add_argument("--experiment", default="smoke")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads of the population side (population=1 keeps 1, its fastest)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.threads < 1:
        ap.error("--threads must be >= 1")
    N = 2 if a.quick else a.population
    reps = 1 if a.quick else a.repeats
    ov = ([] if a.experiment == "default" else [f"experiment={a.experiment}"]) + ["figures=false"]
    def pop_ov(n: int) -> list[str]:
        return [f"population={n}"] + ([f"threads={a.threads}"] if n > 1 and a.threads != 1 else [])

    info = machine()
    raw = {"population_1": [], f"population_{N}": []}
    mse = {}
    with tempfile.TemporaryDirectory(prefix="pop_scaling_") as tmp:
        for r in range(reps):
            for n in ((1, N) if r % 2 == 0 else (N, 1)):
                run = Path(tmp) / f"p{n}_{r}"
                dt, _ = run_timed(train_cmd(run, *ov, *pop_ov(n)))
                raw[f"population_{n}"].append(dt)
                mse[n] = json.loads((run / "metrics.json").read_text())["tracking.mse"]
    med = {k: median(v) for k, v in raw.items()}
    ratio = med[f"population_{N}"] / med["population_1"]
    res = {"value": ratio, "unit": f"wall time ratio population={N} / population=1", "target": TARGET,
           "meets": bool(ratio <= TARGET), "population": N, "experiment": a.experiment,
           "per_member_s": (med[f"population_{N}"] - med["population_1"]) / max(N - 1, 1),
           "raw_s": raw, "median_s": med, "member0_matches_single": bool(mse[1] == mse[N]),
           "repeats": reps, "quick": a.quick, "threads": a.threads,
           "commands": {k: " ".join(["python", "scripts/train.py", "progress=false", *ov, *pop_ov(n)])
                        for k, n in (("population_1", 1), (f"population_{N}", N))},
           "machine": info}
    path = write_result("population_scaling", res, a.out)
    print(table([(k, f"{v:.2f}") for k, v in med.items()], ("side", "median wall s")))
    print(f"value {ratio:.2f}x (target <= {TARGET}x) meets={res['meets']} -> {path}")
    return res


if __name__ == "__main__":
    main()
