"""The scenes a closed-loop evaluation drives through: read from the shards, in scene-id order, with the
frames to replay as history and the frames to simulate."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from core.errors import InputError
from core.scene import SceneArrays
from pipelines.preprocess.shard_reader import in_logs, load_maps, part_names, read_part


@dataclass
class EvalScene:
    """A logged scene and its simulated span: frames [0, start) replay the log as the ego's history (the
    policy only observes them), frames [start, end) are driven by the policy (start is the log's pose)."""

    scene_id: str
    map_id: str
    arrays: SceneArrays
    start: int
    end: int


def load_scenes(split_dir: Path, lane_points: int, crosswalk_points: int, history_frames: int,
                horizon_frames: int | None, num_scenes: int | None = None,
                logs: Sequence[str] | None = None) -> list[EvalScene]:
    """The first ``num_scenes`` scenes of a split by scene id (all if None) long enough to simulate at least
    one step after ``history_frames`` of history; each simulated for ``horizon_frames`` (None: to its end).
    ``logs``: only the scenes of these logs (a log split), None: every scene."""
    if not (split_dir / "scenes").is_dir():
        there = sorted(p.parent.name for p in split_dir.parent.glob("*/scenes") if p.is_dir())
        raise InputError(f"no shards at {split_dir} (converted splits there: {', '.join(there) or 'none'}): run "
                         "`make preprocess` first, or `make benchmark-data` for the benchmark split")
    maps = load_maps(split_dir.parent, lane_points, crosswalk_points)
    scenes = []
    for name in part_names(split_dir):
        for scene_id, map_id, arrays in read_part(split_dir, name, maps):
            if arrays.num_frames < history_frames + 2 or (logs is not None and not in_logs(scene_id, logs)):
                continue
            end = arrays.num_frames if horizon_frames is None else min(arrays.num_frames,
                                                                       history_frames + horizon_frames + 1)
            scenes.append(EvalScene(scene_id, map_id, arrays, history_frames, end))
    scenes.sort(key=lambda s: s.scene_id)
    if not scenes:
        raise InputError(f"{split_dir}: no scene has more than {history_frames + 1} frames")
    if num_scenes is not None and num_scenes > len(scenes):  # a silent shortfall would mislabel the report's N
        which = "" if logs is None else f" of the {len(logs)} listed logs"
        raise InputError(f"{split_dir}: num_scenes={num_scenes}, but the split has {len(scenes)} scenes{which} long "
                         "enough to simulate; pass num_scenes=null for all of them")
    return scenes if num_scenes is None else scenes[:num_scenes]

