"""population=N: N seeds in one process, each equal to the single run with that seed."""
import json

import pytest
import torch

from _util import run_train


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("population")
    pop = root / "pop"
    r = run_train(pop, "experiment=smoke", "figures=false", "population=3", "seed=4", "controller.epochs=6")
    assert r.returncode == 0, r.stderr[-3000:]
    singles = {}
    for s in (4, 5, 6):
        d = root / f"single_{s}"
        r = run_train(d, "experiment=smoke", "figures=false", f"seed={s}", "controller.epochs=6")
        assert r.returncode == 0, r.stderr[-3000:]
        singles[s] = json.loads((d / "metrics.json").read_text())
    return pop, json.loads((pop / "metrics.json").read_text()), singles


def _numeric(m):
    return {k: v for k, v in m.items() if k.startswith(("tracking.", "predictor.", "controller."))
            and isinstance(v, (int, float)) and not isinstance(v, bool)}


def test_members_equal_single_runs(runs):
    # batched over the member dimension, and still bit for bit the single runs
    _, m, singles = runs
    assert m["population.mode"] == "batched"
    assert m["population.size"] == 3
    assert m["population.seeds"] == [4, 5, 6]
    assert len(m["population.per_seed"]) == 3
    for row, s in zip(m["population.per_seed"], (4, 5, 6)):
        assert row["seed"] == s
        ref = _numeric(singles[s])
        got = _numeric(row)
        assert set(ref) == set(got)
        for k, v in ref.items():
            assert got[k] == v, k


def test_two_threads_give_the_same_members(tmp_path):
    # a population's stacked tensors are big enough for torch's intra-op threads (~1.5x
    # with the default config; the default data sizes are used here so that they are:
    # 2 members x 2500 patterns x 6 hidden units is above torch's grain); its reductions
    # stay row-wise per member, so the members are still the one-thread single runs
    cfg = ["experiment=smoke", "figures=false", "excitation.n_sequences=20", "excitation.n_patterns=125",
           "excitation.batch=20000", "controller.epochs=4"]
    r = run_train(tmp_path / "pop", *cfg, "population=2", "seed=7", "threads=2")
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((tmp_path / "pop" / "metrics.json").read_text())
    for row, s in zip(m["population.per_seed"], (7, 8)):
        r = run_train(tmp_path / f"single_{s}", *cfg, f"seed={s}")
        assert r.returncode == 0, r.stderr[-3000:]
        single = json.loads((tmp_path / f"single_{s}" / "metrics.json").read_text())
        assert _numeric(row) == _numeric(single)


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


def test_member_that_reaches_stop_at_mse_stops_alone(tmp_path):
    # a threshold some members reach before others: each stops at its own epoch, with
    # its single run's weights and numbers
    over = ("experiment=smoke", "figures=false", "controller.epochs=8", "+controller.stop_at_mse=1.0")
    r = run_train(tmp_path / "pop", *over, "population=3", "seed=4")
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((tmp_path / "pop" / "metrics.json").read_text())
    assert m["population.mode"] == "batched"
    epochs = []
    for row in m["population.per_seed"]:
        d = tmp_path / f"s{row['seed']}"
        r = run_train(d, *over, f"seed={row['seed']}")
        assert r.returncode == 0, r.stderr[-3000:]
        single = json.loads((d / "metrics.json").read_text())
        assert _numeric(row) == _numeric(single)
        epochs.append(row["controller.epochs"])
    assert len(set(epochs)) > 1, epochs  # otherwise this test checks nothing new


def test_sequential_fallback_for_other_predictors(tmp_path):
    r = run_train(tmp_path / "pop", "experiment=smoke", "figures=false", "predictor=gru", "population=2")
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((tmp_path / "pop" / "metrics.json").read_text())
    assert m["population.mode"] == "sequential"
    assert "predictor" in m["population.sequential_because"]
    r = run_train(tmp_path / "one", "experiment=smoke", "figures=false", "predictor=gru", "seed=1")
    assert r.returncode == 0, r.stderr[-3000:]
    single = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert _numeric(m["population.per_seed"][1]) == _numeric(single)


def test_stacked_modules_compute_each_members_numbers():
    from mobile_nn.models.elman import ModifiedElman
    from mobile_nn.models.mlp import MLPController
    from mobile_nn.models.stacked import StackedElman, StackedMLP, stackable
    from mobile_nn.scaling import Scaling

    sc = Scaling.from_design((-0.45, 1.45), ((-0.25, -1.25, -4.85), (1.75, 1.25, 2.05)), 0.1, 0.306)
    gens = [torch.Generator().manual_seed(s) for s in range(4)]
    preds = [ModifiedElman(sc, generator=g) for g in gens]
    ctrls = [MLPController(sc, generator=g) for g in gens]
    assert stackable(preds, ctrls) is None
    sp, sc_ = StackedElman(preds), StackedMLP(ctrls)
    g = torch.Generator().manual_seed(9)
    u = torch.rand((4, 3, 7, 2), generator=g, dtype=torch.float64)
    q = torch.rand((4, 3, 8, 3), generator=g, dtype=torch.float64)
    pred, states = sp.record_states(u, q)
    par, _ = sp.record_states(u, None, q0=q[..., 0, :], parallel=True)
    z = torch.rand((4, 3, 7, 8), generator=g, dtype=torch.float64)
    out = sc_(z)
    for i in range(4):
        p_i, s_i = preds[i].record_states(u[i], q[i])
        assert torch.equal(pred[i], p_i)
        assert all(torch.equal(a[i], b) for a, b in zip(states, s_i))
        assert torch.equal(par[i], preds[i].record_states(u[i], None, q0=q[i, :, 0], parallel=True)[0])
        assert torch.equal(out[i], ctrls[i](z[i]))
    # unstacking hands every member its own weights back (alpha, beta stay the member's)
    fresh = [ModifiedElman(sc, generator=torch.Generator().manual_seed(100 + i)) for i in range(4)]
    sp.unstack_into(fresh)
    for a, b in zip(fresh, preds):
        assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters()))


def test_unstackable_members_are_named():
    from mobile_nn.models.elman import ModifiedElman
    from mobile_nn.models.mlp import MLPController
    from mobile_nn.models.stacked import stackable
    from mobile_nn.scaling import Scaling

    sc = Scaling.from_design((-0.45, 1.45), ((-0.25, -1.25, -4.85), (1.75, 1.25, 2.05)), 0.1, 0.306)
    preds = [ModifiedElman(sc, hidden=6), ModifiedElman(sc, hidden=7)]
    ctrls = [MLPController(sc), MLPController(sc)]
    assert "differ" in stackable(preds, ctrls)


@pytest.mark.parametrize("extra", [
    # the stacked eager free run and the autograd loss instead of the scripted, written-out ones
    ("predictor.features=trig", "predictor.activation=tanh", "controller.model.activation=tanh"),
    # the H-step loss through the plant's own Jacobian
    ("controller.horizon=2", "jacobian=plant"),
    # the eager closed loop (absolute-pose inputs), the literal frame, float32
    ("controller.model.inputs=paper", "controller.frame=literal", "dtype=float32"),
], ids=["trig-tanh", "horizon-plant", "paper-inputs-float32"])
def test_batched_paths_for_other_variants(tmp_path, extra):
    over = ("experiment=smoke", "figures=false", *extra)
    r = run_train(tmp_path / "pop", *over, "population=2", "seed=7")
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads((tmp_path / "pop" / "metrics.json").read_text())
    assert m["population.mode"] == "batched"
    for row in m["population.per_seed"]:
        d = tmp_path / f"s{row['seed']}"
        r = run_train(d, *over, f"seed={row['seed']}")
        assert r.returncode == 0, r.stderr[-3000:]
        assert _numeric(row) == _numeric(json.loads((d / "metrics.json").read_text()))


def test_tensorboard_has_member0_curves_population_spread_and_hparams(runs):
    from tensorboard.backend.event_processing import event_accumulator as ea

    pop, _, _ = runs
    files = sorted((pop / "tb").glob("events.out.tfevents.*"))
    assert files
    tags, hparams = set(), {}
    for f in files:
        acc = ea.EventAccumulator(str(f), size_guidance={ea.SCALARS: 0, ea.TENSORS: 0})
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
        hparams.update(acc.PluginTagToContent("hparams"))
    for t in ("predictor/series_parallel_mse", "controller/tracking_mse",
              "population/series_parallel_mse_mean", "population/tracking_mse_max"):
        assert t in tags, (t, sorted(tags))
    exp = b"".join(v for k, v in hparams.items() if k.endswith("experiment"))
    assert b"population/tracking.mse.mean" in exp
