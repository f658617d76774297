"""``python -m pipelines.preprocess`` (Hydra; see conf/preprocess.yaml): the driver's command line.

With no dataset given it is a two-job multirun (lyft, nuplan). A job that fails on its input does not stop
the sweep: its reason is kept, the other dataset is converted, and then the command exits 1 with one line
naming every dataset that failed and why (docs/failure-modes.md).
"""

from __future__ import annotations

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from core.config import hydra_entry
from core.errors import InputError, one_line_errors
from pipelines.preprocess.driver import run

BASIC_LAUNCHER = "hydra._internal.core_plugins.basic_launcher.BasicLauncher"
FAILED: list[str] = []  # "<reason> (dataset=<name>)" of every job of this process that failed


@hydra_entry("preprocess")
def main(cfg: DictConfig) -> int:
    """One job: convert one dataset. A failure is kept for ``cli`` to report after the sweep, not raised, so
    the sweep goes on; under another launcher (hydra/launcher=slurm: a process per job) the job itself fails."""
    try:
        status = run(cfg)
        reason = "no frames converted (see the summary above)"
    except InputError as err:
        status, reason = 1, str(err)
    if status:
        failure = f"{reason} (dataset={cfg.dataset.name})"
        if HydraConfig.get().launcher._target_ != BASIC_LAUNCHER:
            with one_line_errors():
                raise InputError(failure)
        FAILED.append(failure)
    return status


def cli() -> None:
    with one_line_errors():
        main()
        if FAILED:
            raise InputError("; ".join(FAILED))


if __name__ == "__main__":
    cli()
