"""``python -m pipelines.preprocess`` (Hydra; see conf/preprocess.yaml): the driver's command line."""

from __future__ import annotations

import sys

from omegaconf import DictConfig

from pipelines.config import hydra_entry
from pipelines.preprocess.driver import ConversionError, run


@hydra_entry("preprocess")
def main(cfg: DictConfig) -> None:
    try:
        status = run(cfg)
    except (ValueError, ConversionError) as err:
        print(f"error: {err}", file=sys.stderr)
        status = 1
    if status:
        sys.exit(status)


if __name__ == "__main__":
    main()
