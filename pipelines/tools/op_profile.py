"""``python -m pipelines.tools.op_profile [overrides] [--steps N]``: where a training step's CPU time goes, by
operator and by operator and input shape (torch.profiler), for the composed ``train`` config.

``profile_step`` says which part of the model a step's time is in; this says which operations (a layout copy, a
tiny batched matmul, a mask cast) and on which tensors, which is what a change to the code has to go after. The
step is ``step_ab``'s (forward, backward, AdamW), one untimed warm-up step first. Writes
``outputs/bench/op_profile.txt``; docs/training.md, "Where a training step goes".
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from core.atomic import write_text_atomic
from pipelines.tools.step_ab import build_side, timed_step, training_batches

OUT = Path("outputs/bench/op_profile.txt")


def op_tables(overrides: list[str], steps: int, rows: int = 30) -> str:
    """The profiler's two tables (by operator; by operator and input shape) over ``steps`` training steps."""
    cfg, module = build_side(overrides)
    batches = training_batches(cfg, steps + 1)
    optimiser = torch.optim.AdamW(module.parameters(), lr=1e-3)
    module.train()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log outside a Trainer
        timed_step(module, optimiser, batches[0])
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            for batch in batches[1:]:
                timed_step(module, optimiser, batch)
    by_op = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)
    by_shape = prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=rows)
    return (f"{steps} training steps of {' '.join(overrides)}, {torch.get_num_threads()} thread(s)\n\n"
            f"By operator:\n{by_op}\nBy operator and input shape:\n{by_shape}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.op_profile", description=__doc__)
    parser.add_argument("--steps", type=int, default=5, help="profiled training steps (after one warm-up step)")
    parser.add_argument("--out", type=Path, default=OUT, help=f"the tables' file (default {OUT})")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the train config (experiment=sample_cpu)")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps must be at least 1, got {args.steps}")
    text = op_tables(args.overrides, args.steps)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out, text)
    print(text)
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
