"""Train the predictor and the controller: ``python scripts/train.py [group=option] [key=value]``.

A run ends with a short summary on stdout: the predictor's and controller's MSEs beside
the paper's figures, where the figures are, the ``tensorboard --logdir`` command, and as
the last line the tracking MSE and the run dir. A population (``population=N``) shows
medians and one line for the members (how many reached the paper's bound, median, worst);
each job of a sweep (``-m``) prints one line, and the sweep its summary's path and best job.

Other libraries' log messages (matplotlib, tensorboard, ...) go to ``<run dir>/train.log``,
not to the console; ``hydra.verbose=true`` (every logger at DEBUG) or
``hydra.verbose=<logger>`` shows them. Exit codes: 0 ok, 2 bad config or override (one
line on stderr), 3 diverged or an unusable checkpoint.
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

from mobile_nn.app import precheck, report_errors, train_main  # noqa: E402
from mobile_nn.errors import ConfigError  # noqa: E402


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    hc = HydraConfig.get()
    _console.quiet_console(hc.verbose)
    out_dir = Path(hc.runtime.output_dir)
    multirun = hc.mode == RunMode.MULTIRUN
    value = report_errors(lambda: train_main(cfg, out_dir), out_dir, multirun=multirun)
    if multirun:
        _console.job_line(out_dir, value)
    else:  # a resumed run continues in its own dir
        _console.train_summary(Path(str(cfg.resume)) if cfg.get("resume") is not None else out_dir)
    return value


if __name__ == "__main__":
    try:
        precheck("config", sys.argv[1:])
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    main()
