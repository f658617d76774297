"""LightningDataModule over the Parquet shards of one dataset (``make preprocess`` output)."""

from __future__ import annotations

from pathlib import Path

import lightning as L
from torch.utils.data.dataloader import default_collate

from core.contract import input_spec
from core.errors import InputError
from core.scene import frames_per_future_step
from datamodules.shard_dataset import EpochDataLoader, ShardWindowDataset
from pipelines.features import ego_perturbation


class ShardDataModule(L.LightningDataModule):
    """Training windows with the ego perturbation, validation windows without; global batch fixed in config.

    The per-device batch is ``global_batch_size / world_size`` (an error if it does not divide), so a run on
    4 GPUs x 5 nodes sees the same batches per step as the paper's configuration whatever the cluster.
    """

    def __init__(self, shards_dir: str, train_split: str, val_split: str, features: dict, inputs: dict,
                 global_batch_size: int = 32, num_workers: int = 0, seed: int = 0, sample_stride: int = 1,
                 val_sample_stride: int = 5, pin_memory: bool = True, train_aggregation: str = "mean",
                 train_logs: list[str] | None = None, val_logs: list[str] | None = None,
                 fixed_windows: int | None = None):
        super().__init__()
        self.shards_dir = Path(shards_dir)
        self.train_split, self.val_split = train_split, val_split
        self.logs = {True: train_logs, False: val_logs}  # the log splits (nuPlan); None: every scene
        self.fixed_windows = fixed_windows  # train and validate on the same first windows (an overfitting check)
        # Counts and the window come from the model's input spec, radii and rates from the feature config.
        self.input_spec = input_spec(features, inputs, frames_per_future_step(features))
        self.lane_points, self.crosswalk_points = features["lane_points"], features["crosswalk_points"]
        self.perturb_std = float(inputs["perturb_std"])
        self.ego_perturbation = ego_perturbation(inputs)  # BC-perturb's (model.inputs.ego_perturb); None when off
        self.global_batch_size, self.num_workers, self.seed = global_batch_size, num_workers, seed
        self.sample_stride, self.val_sample_stride, self.pin_memory = sample_stride, val_sample_stride, pin_memory
        self.batch_size = global_batch_size
        # Every window frame's own targets: a causal network trained per position (CCIL), or a model that asks for
        # them in its input spec (UrbanDriver's unroll: model.inputs.frame_targets).
        self.per_position = train_aggregation == "per_position" or bool(inputs.get("frame_targets", False))

    def per_device_batch(self, world: int) -> int:
        """The per-device batch on ``world`` devices (train.py asks before any process starts)."""
        if self.global_batch_size % world:
            raise InputError(f"datamodule.global_batch_size={self.global_batch_size} is not divisible by the world "
                             f"size {world} (trainer.devices x trainer.num_nodes): choose a multiple of {world}")
        return self.global_batch_size // world

    def setup(self, stage: str | None = None) -> None:
        self.batch_size = self.per_device_batch(self.trainer.world_size if self.trainer is not None else 1)

    def window_dataset(self, split: str, train: bool) -> ShardWindowDataset:
        """The streaming dataset of a split: perturbed (origin noise, ego perturbation) and shuffled for training,
        neither for validation."""
        return ShardWindowDataset(
            str(self.shards_dir / split), self.input_spec, self.perturb_std if train else 0.0,
            self.lane_points, self.crosswalk_points, shuffle=train, seed=self.seed,
            sample_stride=self.sample_stride if train else self.val_sample_stride, per_position=self.per_position,
            logs=self.logs[train], max_samples=self.fixed_windows,
            ego_perturbation=self.ego_perturbation if train else None)

    def _loader(self, split: str, train: bool) -> EpochDataLoader:
        dataset = self.window_dataset(split, train)
        start, skip = 0, 0
        if not train and not dataset.epoch_samples():
            raise InputError(f"{dataset.split_dir}: no validation window (datamodule.val_sample_stride="
                             f"{self.val_sample_stride}, val_logs={self.logs[False]})")
        if train and self.trainer is not None:
            # Resuming: global_step counts every training batch (skipped non-finite steps included), so the
            # batches already consumed in the restored epoch are the steps beyond its earlier epochs.
            start = self.trainer.current_epoch
            dataset.set_epoch(start)
            dataset.batch_size = self.batch_size
            per_epoch = dataset.batches_per_epoch(self.num_workers)
            if not per_epoch:  # Lightning would loop over empty epochs for ever
                raise InputError(f"{dataset.split_dir}: not one training batch of {self.batch_size} windows per "
                                 f"device ({len(dataset)} windows per device with datamodule.sample_stride="
                                 f"{self.sample_stride}): lower datamodule.global_batch_size or sample_stride")
            skip = max(0, self.trainer.global_step - start * per_epoch)
        return EpochDataLoader(dataset, batch_size=self.batch_size, num_workers=self.num_workers,
                               collate_fn=default_collate, pin_memory=self.pin_memory, drop_last=train,
                               start_epoch=start, skip_batches=skip)

    def train_dataloader(self) -> EpochDataLoader:
        return self._loader(self.train_split, train=True)

    def val_dataloader(self) -> EpochDataLoader:
        return self._loader(self.val_split, train=False)
