"""compare.py, the ablation predictors and the H-step predictive loss."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from hydra import compose, initialize_config_dir

from _util import REPO, run_train, train_env
from mobile_nn.app import compare_main, load_run_models, precheck
from mobile_nn.errors import ConfigError
from mobile_nn.control import rollout, train_controller
from mobile_nn.members import Members
from mobile_nn.models import MLPController
from mobile_nn.optim import StageConfig
from mobile_nn.trajectories import get

COMPARE = REPO / "scripts" / "compare.py"


def run_compare(out, *overrides, timeout=300):
    cmd = [sys.executable, str(COMPARE), *overrides, f"hydra.run.dir={out}", "progress=false"]
    return subprocess.run(cmd, cwd=REPO, env=train_env(), capture_output=True, text=True, timeout=timeout)


def test_compare_writes_rows_for_every_pair(smoke_run, tmp_path):
    out = tmp_path / "cmp"
    proc = run_compare(out, "controllers=[neural,neural_adaptive,kanayama,nmpc]",
                       "scenarios=[paper_lemniscate,lemniscate_noise]", "seeds=[0,1]",
                       f"runs=[{smoke_run},{smoke_run}]")
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads((out / "comparison.json").read_text())
    assert {(r["controller"], r["scenario"]) for r in rows} == {
        (c, s) for c in ("neural", "neural_adaptive", "kanayama", "nmpc")
        for s in ("paper_lemniscate", "lemniscate_noise")}
    need = {"controller", "scenario", "tracking_mse_mean", "tracking_mse_std", "final_period_position_rmse_mean",
            "control_effort_mean", "control_smoothness_mean", "step_time_s_mean"}
    for r in rows:
        assert need <= set(r), need - set(r)
        assert r["step_time_s_mean"] > 0 and r["tracking_mse_mean"] >= 0
    # deterministic controllers on a noise-free scenario: the same number for both seeds
    kan = next(r for r in rows if r["controller"] == "kanayama" and r["scenario"] == "paper_lemniscate")
    assert kan["tracking_mse_std"] == 0.0
    # the noise is seeded per seed: two different draws
    noisy = next(r for r in rows if r["controller"] == "kanayama" and r["scenario"] == "lemniscate_noise")
    assert noisy["tracking_mse_std"] > 0
    runs = json.loads((out / "comparison_runs.json").read_text())
    assert len(runs) == 4 * 2 * 2
    assert "| paper_lemniscate | kanayama |" in (out / "comparison.md").read_text()
    assert (out / "figures" / "compare_paper_lemniscate.png").stat().st_size > 10_000
    # the console summary: per scenario the controllers best first, then where the tables are
    lines = [ln.strip() for ln in proc.stdout.splitlines() if ln.strip()]
    for s in ("paper_lemniscate", "lemniscate_noise"):
        ranked = sorted((r for r in rows if r["scenario"] == s), key=lambda r: r["tracking_mse_mean"])
        assert f"{s}  " + ", ".join(f"{r['controller']} {r['tracking_mse_mean']:.2e}" for r in ranked) in lines
    assert any(ln.startswith("tables: ") and str(out / "comparison.md") in ln for ln in lines)
    assert lines[-1] == f"output dir: {out}" and len(lines) <= 12


BAD_COMPARE = [
    (["controllers=[neural,pid]"], "pid"),
    (["scenarios=[mars]"], "mars"),
    (["seeds=[]"], "seeds"),
    (["scenarios=[lemniscate_saturation]", "scenario_defs.lemniscate_saturation.train_overrides=5"],
     "scenario_defs.lemniscate_saturation.train_overrides"),
    (["scenarios=[lemniscate_offset_position]", "scenario_defs.lemniscate_offset_position.knobs.q0_offset=[0.2,nan,0]"],
     "q0_offset"),
    (["+neural_adaptive.adapt_lrr=0.1"], "neural_adaptive.adapt_lrr"),
    (["scenarios=[lemniscate_dynamics]", "+scenario_defs.lemniscate_dynamics.neural_adaptive.adapt_dealy=1"],
     "scenario_defs.lemniscate_dynamics.neural_adaptive.adapt_dealy"),
    (["scenarios=[paper_lemniscate]", "+scenario_defs.paper_lemniscate.neural_adaptive=3"],
     "scenario_defs.paper_lemniscate.neural_adaptive"),
]


@pytest.mark.parametrize("args, key", BAD_COMPARE, ids=[a[-1] for a, _ in BAD_COMPARE])
def test_compare_bad_names_one_line_in_process(tmp_path, args, key):
    """The script's own path (precheck, compose, compare_main) fails before any work."""
    out = tmp_path / "c"
    with pytest.raises(ConfigError) as ei:
        precheck("compare", args)
        with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
            cfg = compose("compare", overrides=args)
        compare_main(cfg, out)
    msg = str(ei.value).strip()
    assert "\n" not in msg and key in msg, msg
    assert not out.exists() or not any(out.rglob("*.json")), "compare wrote results before failing"


def test_compare_bad_name_on_the_command_line(tmp_path):
    proc = run_compare(tmp_path / "c", "controllers=[neural,pid]")
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "pid" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("predictor", ["elman_plain", "gru", "narx"])
def test_ablation_predictors_train_and_reload(tmp_path, predictor):
    run = tmp_path / predictor
    proc = run_train(run, "experiment=smoke", f"predictor={predictor}", "figures=false")
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads((run / "metrics.json").read_text())
    assert m["status"] == "ok"
    pred, ctrl = load_run_models(run)
    assert pred.metadata()["name"] == predictor
    if predictor == "elman_plain":
        assert torch.all(pred.alpha == 0) and torch.all(pred.beta == 1)


def test_jacobian_plant_group(tmp_path):
    run = tmp_path / "plant"
    proc = run_train(run, "experiment=smoke", "jacobian=plant", "figures=false")
    assert proc.returncode == 0, proc.stderr[-2000:]
    import yaml

    assert yaml.safe_load((run / "config.yaml").read_text())["controller"]["jacobian"] == "plant"


def _train(c, robot, ref, q0, cfg, **kw):
    return train_controller(Members([c]), None, robot, ref.q_ext, q0, ref.n_steps, cfg, jacobian="plant",
                            progress=False, **kw)


def test_horizon_loss_looks_ahead(robot, scaling):
    """H = 1 is the paper's one-step loss; H > 1 changes the gradient (it sees further
    reference samples) and still trains; invalid H is refused."""
    traj = get("lemniscate")
    ref = traj.reference(30, robot.Ts)
    q0 = torch.tensor(traj.start_pose(), dtype=torch.float64)
    cfg = StageConfig(epochs=3, lr=0.01, keep_best=False)
    out = {}
    for H in (1, 3):
        c = MLPController(scaling, generator=torch.Generator().manual_seed(0))
        _train(c, robot, ref, q0, cfg, horizon=H)
        with torch.no_grad():
            out[H] = rollout(c, robot, ref.q_ext, q0, ref.n_steps).q
    assert not torch.equal(out[1], out[3])
    c = MLPController(scaling, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="horizon"):
        _train(c, robot, ref, q0, cfg, horizon=0)
    with pytest.raises(ValueError, match="lookahead"):
        _train(c, robot, ref, q0, cfg, horizon=20)
    with pytest.raises(ValueError, match="batched"):
        _train(c, robot, ref, q0, StageConfig(epochs=1, mode="per_pattern"), horizon=2)


def test_horizon_one_equals_default(robot, scaling):
    traj = get("lemniscate")
    ref = traj.reference(20, robot.Ts)
    q0 = torch.tensor(traj.start_pose(), dtype=torch.float64)
    cfg = StageConfig(epochs=2, lr=0.01, keep_best=False)
    a = MLPController(scaling, generator=torch.Generator().manual_seed(1))
    b = MLPController(scaling, generator=torch.Generator().manual_seed(1))
    _train(a, robot, ref, q0, cfg)
    _train(b, robot, ref, q0, cfg, horizon=1)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_a_scenarios_neural_adaptive_overrides_reach_its_tracker(smoke_run, tmp_path):
    """The dynamics scenario's adapt_delay=1 is what its adapting controller runs with: the
    same run with the delay set back to 0 adapts differently."""
    base = ["controllers=[neural_adaptive]", "scenarios=[lemniscate_dynamics]", "seeds=[0]", f"runs=[{smoke_run}]",
            "progress=false", "scenario_defs.lemniscate_dynamics.knobs.periods=0.4"]
    mse = []
    for extra in ([], ["scenario_defs.lemniscate_dynamics.neural_adaptive.adapt_delay=0"]):
        with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
            cfg = compose("compare", overrides=base + extra)
        compare_main(cfg, tmp_path / f"c{len(mse)}")
        mse.append(json.loads((tmp_path / f"c{len(mse)}" / "comparison_runs.json").read_text())[0]["tracking.mse"])
    assert cfg.scenario_defs.lemniscate_dynamics.neural_adaptive.adapt_delay == 0
    assert mse[0] != mse[1]


def test_a_scenario_with_train_overrides_is_evaluated_with_its_own_runs(tmp_path):
    """The saturation scenario's neural runs are trained with the same actuator bound that
    the scenario applies; the other scenarios keep the plain runs."""
    out = tmp_path / "cmp"
    proc = run_compare(out, "controllers=[neural]", "scenarios=[paper_lemniscate,lemniscate_saturation]", "seeds=[0]",
                       'train_overrides=["experiment=smoke"]')
    assert proc.returncode == 0, proc.stderr[-3000:]
    plain, bounded = out / "train" / "seed0", out / "train" / "seed0_controller.v_max=1.0"
    assert json.loads((plain / "metrics.json").read_text())["status"] == "ok"
    cfg = (bounded / "config.yaml").read_text()
    assert "v_max: 1.0" in cfg and "v_max: null" in (plain / "config.yaml").read_text()
    runs = json.loads((out / "comparison_runs.json").read_text())
    assert {r["scenario"] for r in runs} == {"paper_lemniscate", "lemniscate_saturation"}
    # the bounded controller never commands beyond the bound, so the scenario clips nothing
    _, ctrl = load_run_models(bounded)
    assert ctrl.v_max == 1.0
