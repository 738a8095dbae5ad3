"""Train the predictor and the controller: ``python scripts/train.py [group=option] [key=value]``."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.types import RunMode  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from mobile_nn.app import precheck, report_errors, train_main  # noqa: E402
from mobile_nn.errors import ConfigError  # noqa: E402


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    hc = HydraConfig.get()
    out_dir = Path(hc.runtime.output_dir)
    return report_errors(lambda: train_main(cfg, out_dir), out_dir, multirun=hc.mode == RunMode.MULTIRUN)


if __name__ == "__main__":
    try:
        precheck("config", sys.argv[1:])
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    main()
