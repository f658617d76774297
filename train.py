"""``python train.py``: train PhysVarMix on the shards of a dataset (Hydra; see conf/train.yaml).

Checks the config group choices and trains (``pipelines.training.train``: builds the datamodule, the
LightningModule, the logger and callbacks from the config, saves the resolved config in the run folder, trains,
and prints a summary line), then prints the run folder as the last line. An expected failure (missing shards, a
bad setting, a foreign checkpoint) is one ``error:`` line and exit 1.
"""

from __future__ import annotations

import os

# Read once, when torch loads its OpenMP runtime, so set before the imports below: threads that sleep at a
# barrier instead of spinning (pipelines/cpu_runtime.py; an OMP_WAIT_POLICY in the environment wins).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from core.config import hydra_entry
from core.errors import one_line_errors
from pipelines.setting_checks import check_choices
from pipelines.training import train


@hydra_entry("train")
def main(cfg: DictConfig) -> None:
    with one_line_errors():
        check_choices(HydraConfig.get().runtime.choices)
        run_dir = train(cfg)
    print(run_dir)


if __name__ == "__main__":
    main()
