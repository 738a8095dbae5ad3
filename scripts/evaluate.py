"""Evaluate a controller: ``python scripts/evaluate.py run=<train run dir> [trajectory=...] [scenario.<knob>=...]``.

An evaluation ends with a short summary on stdout: controller, trajectory and scenario,
position / heading RMSE (per period when there are several), where metrics.json, the
rollout and the figures are, the ``tensorboard --logdir`` command, and as the last line
the tracking MSE and the output dir (one line per job in a sweep, ``-m``).

Other libraries' log messages go to ``<output dir>/evaluate.log``, not to the console;
``hydra.verbose=true`` shows them. Exit codes: 0 ok, 2 bad config or override (one line on
stderr), 3 a missing or unusable run/checkpoint.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _console  # noqa: E402  (before the library: it holds what libraries log on import)

if __name__ == "__main__":
    _console.reuse_freed_memory()  # before the heavy imports: it restarts the process

_console.hold_import_logs()

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from mobile_nn.app import precheck, evaluate_main, report_errors  # noqa: E402
from mobile_nn.errors import ConfigError  # noqa: E402


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def main(cfg: DictConfig) -> float:
    hc = HydraConfig.get()
    _console.quiet_console(hc.verbose)
    out_dir = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    value = report_errors(lambda: evaluate_main(cfg, out_dir), out_dir, multirun=multirun)
    if multirun:
        _console.job_line(out_dir, value)
    else:
        _console.evaluate_summary(out_dir)
    return value


if __name__ == "__main__":
    try:
        precheck("evaluate", sys.argv[1:])
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    main()
