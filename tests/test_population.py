"""population=N: N seeds in one process, each equal to the single run with that seed."""
import json

import pytest
import torch

from _util import run_train


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("population")
    pop = root / "pop"
    r = run_train(pop, "experiment=smoke", "figures=false", "population=3", "seed=4")
    assert r.returncode == 0, r.stderr[-3000:]
    singles = {}
    for s in (4, 5, 6):
        d = root / f"single_{s}"
        r = run_train(d, "experiment=smoke", "figures=false", f"seed={s}")
        assert r.returncode == 0, r.stderr[-3000:]
        singles[s] = json.loads((d / "metrics.json").read_text())
    return pop, json.loads((pop / "metrics.json").read_text()), singles


def _numeric(m):
    return {k: v for k, v in m.items() if k.startswith(("tracking.", "predictor.", "controller."))
            and isinstance(v, (int, float)) and not isinstance(v, bool)}


def test_members_equal_single_runs(runs):
    _, m, singles = runs
    assert m["population.size"] == 3
    assert m["population.seeds"] == [4, 5, 6]
    assert len(m["population.per_seed"]) == 3
    for row, s in zip(m["population.per_seed"], (4, 5, 6)):
        assert row["seed"] == s
        ref = _numeric(singles[s])
        got = _numeric(row)
        assert set(ref) == set(got)
        for k, v in ref.items():
            assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_summary_keys(runs):
    _, m, singles = runs
    track = [k for k in singles[4] if k.startswith("tracking.") and isinstance(singles[4][k], float)]
    assert track
    for k in track:
        vals = [singles[s][k] for s in (4, 5, 6)]
        assert m[f"population.{k}.mean"] == pytest.approx(sum(vals) / 3, rel=1e-9, abs=1e-12)
        assert m[f"population.{k}.min"] == pytest.approx(min(vals), rel=1e-9, abs=1e-12)
        assert m[f"population.{k}.max"] == pytest.approx(max(vals), rel=1e-9, abs=1e-12)
        assert m[f"population.{k}.std"] >= 0
    # the top-level metrics are member 0's
    assert m["tracking.mse"] == pytest.approx(singles[4]["tracking.mse"], rel=1e-9)


def test_outputs(runs):
    pop, _, _ = runs
    for name in ("predictor.pt", "controller.pt", "rollout.npz", "population_models.pt"):
        assert (pop / name).is_file(), name
    models = torch.load(pop / "population_models.pt", weights_only=True)
    assert models["seeds"] == [4, 5, 6]
    assert len(models["predictor"]) == len(models["controller"]) == 3
    assert all((pop / "members" / str(i) / "metrics.json").is_file() for i in range(3))
