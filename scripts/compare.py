"""Compare controllers side by side: ``python scripts/compare.py [controllers=[...]] [scenarios=[...]] [seeds=[...]]``."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from mobile_nn.app import compare_main, precheck, report_errors  # noqa: E402
from mobile_nn.errors import ConfigError  # noqa: E402


@hydra.main(version_base="1.3", config_path="../conf", config_name="compare")
def main(cfg: DictConfig) -> float:
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    return report_errors(lambda: compare_main(cfg, out_dir), out_dir)


if __name__ == "__main__":
    try:
        precheck("compare", sys.argv[1:])
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    main()
