"""A Lightning callback that draws the model's predictions on a few fixed validation scenes after every
validation: a PNG in the run folder (``figures/val_step<N>.png``) and, with a wandb logger, an image in wandb."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import numpy as np
from lightning.pytorch.loggers import WandbLogger
from matplotlib.figure import Figure

from core.atomic import atomic_path
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.preprocess.shard_reader import load_maps, part_names, read_part
from pipelines.visualise.bev import FUTURE_STEPS, PANEL_IN, render_frame
from pipelines.visualise.predict import predicted_plan


class ValidationBEV(L.Callback):
    """The first ``num_scenes`` scenes of the validation split's first part, at the middle frame."""

    def __init__(self, footprint: dict, num_scenes: int = 4, step_s: float = 0.2) -> None:
        self.footprint, self.num_scenes, self.step_s = EgoFootprint(**footprint), num_scenes, step_s
        self._scenes = None

    def _load(self, datamodule) -> list:
        dataset = datamodule.window_dataset(datamodule.val_split, train=False)
        split = dataset.split_dir
        maps = load_maps(split.parent, dataset.lane_points, dataset.crosswalk_points)
        scenes = [(sid, s) for sid, _, s in read_part(split, part_names(split)[0], maps)][: self.num_scenes]
        return [(sid, s, s.num_frames // 2) for sid, s in scenes], dataset.features

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero or self.num_scenes <= 0:
            return
        if self._scenes is None:
            self._scenes = self._load(trainer.datamodule)
        scenes, features = self._scenes
        plan = predicted_plan(pl_module.model, [(s, t) for _, s, t in scenes], features, self.step_s)
        fig = Figure(figsize=(PANEL_IN * len(scenes), PANEL_IN + 0.3), dpi=100, layout="constrained")
        for b, (ax, (sid, s, t)) in enumerate(zip(fig.subplots(1, len(scenes), squeeze=False)[0], scenes,
                                                  strict=True)):
            pose = np.append(s.ego_xy[t], s.ego_yaw[t])
            render_frame(ax, s, t, pose, self.footprint, b, plan, s.ego_xy[t + 1: t + 1 + FUTURE_STEPS],
                         title=f"{sid} @ {t}, step {trainer.global_step}")
        path = Path(trainer.default_root_dir) / "figures" / f"val_step{trainer.global_step}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
        if isinstance(trainer.logger, WandbLogger):
            trainer.logger.log_image("val/bev", [str(path)], step=trainer.global_step)
