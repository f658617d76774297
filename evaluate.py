"""``python evaluate.py ckpt=PATH``: closed-loop evaluation of a checkpoint on the logged scenes of a dataset
(Hydra; see conf/evaluate.yaml); ``mode=open_loop`` scores the validation windows instead.

Closed loop: loads the scenes from the shards, drives them with the policy in the log-replay simulator for every
seed, scores them with the closed-loop torchmetrics (scenes split over DDP ranks, metrics reduced), drives the
same scenes with the reference policies (constant velocity, log replay), and writes report.json, report.md,
per_scene.csv, rollouts/ (Parquet) and figures into the run folder, whose path is the last line printed.
Open loop: the policy's and constant velocity's ADE / FDE / minADE / minFDE / miss rate over the unperturbed
validation windows, into report.json and report.md. The work is ``pipelines.evaluation.evaluate``'s.
"""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig

from core.config import hydra_entry
from core.errors import one_line_errors
from pipelines.closed_loop.report import summary_line
from pipelines.evaluation import evaluate


@hydra_entry("evaluate")
def main(cfg: DictConfig) -> None:
    with one_line_errors():
        run_dir = evaluate(cfg)
    report = Path(run_dir) / "report.json"
    if report.is_file():  # rank 0 wrote it
        print(summary_line(json.loads(report.read_text())))
        print(run_dir)


if __name__ == "__main__":
    main()
