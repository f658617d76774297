"""Stream causal-window samples from Parquet shards, split exactly over DDP ranks and dataloader workers.

Every sample is (part file, scene, end frame t). The epoch's sample list is the parts in an epoch-seeded
order, each part's samples in order; rank r, worker w of W workers gets one contiguous slice of equal length
(the remainder, fewer than ranks x workers samples, is dropped, like DistributedSampler(drop_last=True)),
so every kept sample is seen exactly once per epoch over all ranks, each worker reads only the parts its
slice touches, and all ranks yield the same number of batches (no DDP hang). Shuffling is epoch-seeded:
the order of the parts and the order of the samples inside each part (a shuffle buffer one part long).
Each sample's perturbation noise comes from a generator seeded by (seed, epoch, part, scene, t), so the
samples are identical whatever the number of workers; only their grouping into batches depends on it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from core.contract import InputSpec
from core.errors import InputError
from core.perturbation import EgoPerturbation
from core.scene import MapArrays
from pipelines.features import build_sample
from pipelines.preprocess.shard_reader import in_logs, load_maps, part_names, read_part
from pipelines.preprocess.shards import SCENE_TABLES


@dataclass(frozen=True)
class SampleIndex:
    """The samples of one split: for each part, its scenes' ids and end frames."""

    parts: tuple[str, ...]
    scene_ids: tuple[tuple[str, ...], ...]
    frames: tuple[tuple[int, ...], ...]  # frames per scene, aligned with scene_ids

    @classmethod
    def scan(cls, split_dir: Path, logs: Sequence[str] | None = None) -> SampleIndex:
        """``logs``: keep only the scenes of these logs (the devkit's log splits; None keeps every scene);
        the others get 0 frames, so they yield no sample and the scene positions in each part stay valid."""
        parts = tuple(part_names(split_dir))
        ids, frames = [], []
        for name in parts:
            for table_name in SCENE_TABLES:  # a truncated file has lost its footer: found here, before training
                with unreadable_part(split_dir / table_name / name):
                    pq.read_metadata(split_dir / table_name / name)
            with unreadable_part(split_dir / "scenes" / name):
                table = pq.read_table(split_dir / "scenes" / name, columns=["scene_id", "num_frames"])
            part_ids = table.column("scene_id").to_pylist()
            counts = table.column("num_frames").to_pylist()
            if logs is not None:
                counts = [n if in_logs(i, logs) else 0 for i, n in zip(part_ids, counts, strict=True)]
            ids.append(tuple(part_ids))
            frames.append(tuple(counts))
        if not parts:
            raise InputError(f"{split_dir}: no shards (run `make preprocess` first)")
        if logs is not None and not any(n for part in frames for n in part):
            raise InputError(f"{split_dir}: no scene of the logs {list(logs)} in these shards")
        return cls(parts, tuple(ids), tuple(frames))


@contextmanager
def unreadable_part(path: Path) -> Iterator[None]:
    """Reading a Parquet part: a truncated or corrupt file (pyarrow's ArrowInvalid, or an OSError) is a one-line
    error naming it."""
    try:
        yield
    except (pa.ArrowException, OSError) as err:
        raise InputError(f"{path}: unreadable Parquet part, truncated or corrupt ({type(err).__name__}: {err}); "
                         "restore it or convert the dataset again (make preprocess)") from None


def distributed_slot() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class ShardWindowDataset(IterableDataset):
    """Causal-window samples of one split as dicts of numpy arrays (collated by the DataLoader)."""

    def __init__(self, split_dir: str, features: InputSpec, perturb_std: float, lane_points: int,
                 crosswalk_points: int, shuffle: bool, seed: int, sample_stride: int = 1, per_position: bool = False,
                 logs: Sequence[str] | None = None, max_samples: int | None = None,
                 ego_perturbation: EgoPerturbation | None = None):
        self.split_dir = Path(split_dir)
        self.features = features
        self.perturb_std = perturb_std
        self.ego_perturbation = ego_perturbation  # BC-perturb's pose perturbation and refit (training only)
        self.lane_points, self.crosswalk_points = lane_points, crosswalk_points
        self.shuffle, self.seed = shuffle, seed
        self.sample_stride = sample_stride
        self.max_samples = max_samples  # only the split's first windows (in order, shuffled among themselves)
        self.per_position = per_position  # every window frame's own targets (causal.train_aggregation)
        self.index = SampleIndex.scan(self.split_dir, logs)
        self.epoch = 0
        self.skip_batches, self.batch_size = 0, 1  # set by EpochDataLoader when a run resumes mid-epoch
        self._maps: dict[str, MapArrays] | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _end_frames(self, num_frames: int) -> range:
        return range(0, max(num_frames - self.features.future_stride, 0), self.sample_stride)

    def epoch_samples(self) -> list[tuple[int, int, int]]:
        """(part, scene, t) in this epoch's order; with ``max_samples`` the same first windows every epoch."""
        rng = np.random.default_rng([self.seed, self.epoch])
        if self.max_samples is not None:
            fixed = [(p, s, t) for p in range(len(self.index.parts)) for s, n in enumerate(self.index.frames[p])
                     for t in self._end_frames(n)][: self.max_samples]
            return [fixed[i] for i in rng.permutation(len(fixed))] if self.shuffle else fixed
        order = rng.permutation(len(self.index.parts)) if self.shuffle else np.arange(len(self.index.parts))
        out = []
        for p in order:
            part = [(int(p), s, t) for s, n in enumerate(self.index.frames[p]) for t in self._end_frames(n)]
            out += [part[i] for i in rng.permutation(len(part))] if self.shuffle else part
        return out

    def __len__(self) -> int:
        """Samples one rank yields per epoch (all its workers together)."""
        return len(self.epoch_samples()) // distributed_slot()[1]

    def worker_slices(self, workers: int) -> list[list[tuple[int, int, int]]]:
        """This rank's contiguous slice of the epoch cut into one slice per worker (lengths differ by at most
        one)."""
        rank, world = distributed_slot()
        samples = self.epoch_samples()
        per_rank = len(samples) // world
        base = rank * per_rank
        return [samples[base + per_rank * w // workers: base + per_rank * (w + 1) // workers] for w in range(workers)]

    def batches_per_epoch(self, workers: int) -> int:
        """Full batches this rank yields per epoch (the DataLoader drops each worker's incomplete last batch)."""
        return sum(len(s) // self.batch_size for s in self.worker_slices(max(workers, 1)))

    def my_samples(self) -> list[tuple[int, int, int]]:
        """This worker's samples. When resuming after ``skip_batches`` batches, the DataLoader again asks
        worker 0 first: worker w takes over the slice of worker (w + skip) % W and drops the batches that
        slice already gave, so the batch sequence continues exactly where it stopped."""
        info = get_worker_info()
        workers, worker = (info.num_workers, info.id) if info is not None else (1, 0)
        n = self.skip_batches
        original = (worker + n) % workers
        done = max(0, (n - original + workers - 1) // workers)  # batches k < n with k % W == original
        return self.worker_slices(workers)[original][done * self.batch_size:]

    def maps(self) -> dict[str, MapArrays]:
        """The split's maps, loaded once per process (EpochDataLoader loads them before its workers fork, so
        each new epoch's workers inherit them instead of reading them again)."""
        if self._maps is None:
            self._maps = load_maps(self.split_dir.parent, self.lane_points, self.crosswalk_points)
        return self._maps

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        maps = self.maps()
        loaded_part, scenes = -1, []
        for part, scene, t in self.my_samples():
            if part != loaded_part:
                with unreadable_part(self.split_dir / "*" / self.index.parts[part]):
                    scenes = [s for _, _, s in read_part(self.split_dir, self.index.parts[part], maps)]
                loaded_part = part
            rng = np.random.default_rng([self.seed, self.epoch, part, scene, t])
            sample = build_sample(scenes[scene], t, self.features, self.perturb_std, rng, self.per_position,
                                  self.ego_perturbation)
            sample["sample_id"] = f"{self.index.scene_ids[part][scene]}@{t}"  # for checks and debugging
            yield sample


class EpochDataLoader(DataLoader):
    """A DataLoader that tells its IterableDataset the epoch each time an epoch's iteration starts.

    Lightning only calls ``set_epoch`` on samplers; worker processes are created when iteration starts, so
    setting the epoch here reaches every worker's copy of the dataset.
    """

    def __init__(self, *args, start_epoch: int = 0, skip_batches: int = 0, **kwargs):
        super().__init__(*args, **kwargs)
        self._next_epoch = start_epoch
        self._skip_batches = skip_batches  # the first epoch's batches already trained on (mid-epoch resume)

    def __iter__(self):
        if self.num_workers:
            self.dataset.maps()
        self.dataset.set_epoch(self._next_epoch)
        self.dataset.skip_batches, self.dataset.batch_size = self._skip_batches, self.batch_size
        self._next_epoch += 1
        self._skip_batches = 0
        return super().__iter__()

    # Lightning warns on a mid-epoch resume unless the training loader has this (stateful) interface. Ours resumes
    # exactly without a stored position: the datamodule rebuilds it at the restored global step (start_epoch,
    # skip_batches); a position counted here would run ahead, as Lightning fetches a batch in advance.
    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        pass
