"""``python -m pipelines.visualise``: bird's-eye-view PNGs of chosen scenes of a converted split, one file per
scene with one panel per chosen frame, with a checkpoint's predictions (``--ckpt``) if given (see ``--help``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pyarrow as pa
from tqdm import tqdm

from core.config import CONF_DIR
from core.errors import InputError, print_error
from pipelines.preprocess.shard_reader import load_maps, part_names, read_checked, read_manifest, read_part

FOOTPRINTS = sorted(p.stem for p in (CONF_DIR / "footprint").glob("*.yaml"))


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m pipelines.visualise", description=__doc__)
    p.add_argument("--shards", type=Path, required=True, help="a converted split, e.g. data/shards/lyft/validate")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--scenes", type=int, default=1, help="render the first N scenes by scene id")
    which.add_argument("--scene-ids", type=lambda s: s.split(","), help="comma-separated scene ids to render")
    p.add_argument("--frames", type=lambda s: [int(f) for f in s.split(",")], default=[0],
                   help="comma-separated frame indices, one panel each")
    p.add_argument("--footprint", choices=FOOTPRINTS, help="the ego box (default: the shards' dataset)")
    p.add_argument("--ckpt", type=Path, help="a train.py checkpoint: draw its modes, NMS samples and MPC plan")
    p.add_argument("--out", type=Path, default=Path("outputs/bev"), help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def chosen_scenes(split: Path, args: argparse.Namespace) -> list[str]:
    """The scene ids to render, in order, checked (with the frames) against the scene tables of the parts the
    split's manifest lists (a part left in the folder but not listed is not the split's)."""
    digests = read_manifest(split).get("digests", {})
    parts = [read_checked(split, "scenes", name, digests).select(["scene_id", "num_frames"])
             for name in part_names(split)]
    table = pa.concat_tables(parts).to_pydict() if parts else {"scene_id": [], "num_frames": []}
    frames = dict(sorted(zip(table["scene_id"], table["num_frames"], strict=True)))
    if args.scene_ids is None:
        if args.scenes < 1:
            raise InputError(f"--scenes must be >= 1, got {args.scenes}")
        wanted = list(frames)[: args.scenes]
    else:
        wanted = list(dict.fromkeys(args.scene_ids))
        unknown = [s for s in wanted if s not in frames]
        if unknown:
            raise InputError(f"unknown scene id {unknown[0]!r} in {split} (it has {len(frames)} scenes, "
                             f"{next(iter(frames))} .. {next(reversed(frames))})")
    for scene_id in wanted:
        bad = [t for t in args.frames if not 0 <= t < frames[scene_id]]
        if bad:
            raise InputError(f"frame {bad[0]} is out of range for scene {scene_id} in {split} "
                             f"(it has {frames[scene_id]} frames)")
    return wanted


def render(args: argparse.Namespace) -> list[Path]:
    """Render the chosen scenes, streaming the split part by part; the written paths in the chosen order."""
    split = args.shards
    if not (split / "scenes").is_dir():
        raise InputError(f"no shards at {split}: run `make preprocess` first")
    info = read_manifest(split)  # an unreadable or invalid manifest is one line naming it
    wanted = chosen_scenes(split, args)
    # Imported once the input is checked: torch and the metrics take seconds to load, a bad input none.
    from omegaconf import OmegaConf

    from pipelines.closed_loop.footprint import EgoFootprint
    from pipelines.visualise.bev import render_scene_frames

    footprint = EgoFootprint(**OmegaConf.load(CONF_DIR / "footprint" / f"{args.footprint or info['dataset']}.yaml"))
    features = info["config"]["features"]
    predict = _predictor(args.ckpt, features) if args.ckpt is not None else None
    maps = load_maps(split.parent, features["lane_points"], features["crosswalk_points"])
    written = {}
    with tqdm(total=len(wanted), desc="scenes", unit="scene", disable=args.quiet) as bar:
        for name in part_names(split):
            for scene_id, _, arrays in read_part(split, name, maps):
                if scene_id in wanted:
                    path = args.out / f"{scene_id.replace('/', '_')}.png"
                    plan = predict([(arrays, t) for t in args.frames]) if predict else None
                    written[scene_id] = render_scene_frames(arrays, args.frames, footprint, path, title=scene_id,
                                                            plan=plan)
                    bar.update()
            if len(written) == len(wanted):
                break
    return [written[s] for s in wanted]


def _predictor(ckpt: Path, features: dict):
    """items -> Plan with the checkpoint's model on the shards' feature settings."""
    from core.contract import input_spec
    from core.scene import frames_per_future_step
    from pipelines.registry import load_checkpoint
    from pipelines.visualise.predict import predicted_plan

    module = load_checkpoint(ckpt)
    fc = input_spec(features, dict(module.hparams["inputs"]), frames_per_future_step(features))
    return lambda items: predicted_plan(module.model, items, fc, features["future_step_s"])


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    try:
        paths = render(args)
    except InputError as err:
        return print_error(err)
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
