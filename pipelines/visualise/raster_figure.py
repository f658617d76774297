"""A BEV figure of one raster (docs/figures/raster_sample.png): the picture of all channels beside each channel
on its own, so that what the network sees can be checked by eye.

``python -m pipelines.visualise.raster_figure --shards data/shards/lyft/train --scene 6 --frame 130``
draws the raster (Raster-perturb's paper-size settings, no perturbation) of that frame of that scene.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from core.atomic import atomic_path
from core.contract import RasterConfig
from core.errors import InputError, print_error
from pipelines.raster import raster_image

COLUMNS = 5  # channel panels per row


def save_raster_figure(raster: np.ndarray, cfg: RasterConfig, path: Path, title: str = "") -> Path:
    """Write the figure of ``raster`` (C, H, W) to ``path`` (PNG): the composed picture (map, agents, ego; older
    boxes fainter) above one panel per channel. Returns the path."""
    names = cfg.channel_names
    if raster.shape != (len(names), cfg.size_px, cfg.size_px):
        raise InputError(f"a raster of shape {raster.shape} does not match its config's "
                         f"({len(names)}, {cfg.size_px}, {cfg.size_px})")
    rows = -(-len(names) // COLUMNS)
    fig = Figure(figsize=(2.0 * COLUMNS, 2.0 * (rows + 3)), dpi=80, layout="constrained")
    grid = fig.add_gridspec(rows + 3, COLUMNS)
    main = fig.add_subplot(grid[:3, 1:4])
    main.imshow(raster_image(raster, cfg), interpolation="nearest")
    main.set_title(title or f"{cfg.size_px} x {cfg.size_px} px at {cfg.pixel_m} m, ego at {cfg.ego_center}",
                   fontsize=9)
    main.set_axis_off()
    for i, name in enumerate(names):
        ax = fig.add_subplot(grid[3 + i // COLUMNS, i % COLUMNS])
        ax.imshow(raster[i], cmap="gray_r", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(name, fontsize=8)
        ax.set_axis_off()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)


def main(argv: list[str] | None = None) -> int:
    from core.contract import InputSpec
    from pipelines.features import sample_frame
    from pipelines.preprocess.shard_reader import load_maps, part_names, read_part
    from pipelines.raster import rasterise

    parser = argparse.ArgumentParser(prog="python -m pipelines.visualise.raster_figure", description=__doc__)
    parser.add_argument("--shards", type=Path, required=True, help="a converted split, e.g. data/shards/lyft/train")
    parser.add_argument("--scene", type=int, default=0, help="the scene's position in the split's parts")
    parser.add_argument("--frame", type=int, default=50)
    parser.add_argument("--out", type=Path, default=Path("docs/figures/raster_sample.png"))
    args = parser.parse_args(argv)
    try:
        if not (args.shards / "scenes").is_dir():
            raise InputError(f"no shards at {args.shards}: run `make preprocess` first")
        maps = load_maps(args.shards.parent, 20, 13)
        scenes = [s for name in part_names(args.shards) for _, _, s in read_part(args.shards, name, maps)]
        if not 0 <= args.scene < len(scenes) or not 0 <= args.frame < scenes[args.scene].num_frames:
            raise InputError(f"{args.shards}: no scene {args.scene} with a frame {args.frame}")
        scene, cfg = scenes[args.scene], RasterConfig()
        origin, heading = sample_frame(scene, args.frame, InputSpec(frame="ego"))
        save_raster_figure(rasterise(scene, args.frame, origin, heading, cfg), cfg, args.out,
                           f"{args.shards.parent.name} scene {args.scene}, frame {args.frame}")
    except InputError as err:
        return print_error(err)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
