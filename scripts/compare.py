"""Compare controllers side by side: ``python scripts/compare.py [controllers=[...]] [scenarios=[...]] [seeds=[...]]``.

A comparison ends with a short summary on stdout: per scenario the controllers by mean
tracking MSE, best first, then where comparison.md / comparison.json and the figures are
(the full table is comparison.md).

Other libraries' log messages go to ``<output dir>/compare.log``, not to the console;
``hydra.verbose=true`` shows them. Exit codes: 0 ok, 2 bad config or override (one line on
stderr), 3 a missing or unusable run/checkpoint.
"""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import _console  # noqa: E402  (before the library: it holds what libraries log on import)

if __name__ == "__main__":
    _console.reuse_freed_memory()  # before the heavy imports: it restarts the process

_console.hold_import_logs()

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from mobile_nn.app import compare_main, precheck, report_errors  # noqa: E402
from mobile_nn.errors import ConfigError  # noqa: E402


@hydra.main(version_base="1.3", config_path="../conf", config_name="compare")
def main(cfg: DictConfig) -> float:
    hc = HydraConfig.get()
    _console.quiet_console(hc.verbose)
    out_dir = Path(hc.runtime.output_dir)
    t0 = time.perf_counter()
    value = report_errors(lambda: compare_main(cfg, out_dir), out_dir)
    _console.compare_summary(out_dir, time.perf_counter() - t0)
    return value


if __name__ == "__main__":
    try:
        precheck("compare", sys.argv[1:])
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    main()
