"""Mixed precision on the CPU (CPU autocast takes the GPU's path): bf16 and fp16 training steps, closed-loop
evaluation under autocast, a bf16 forward pass against float32, and the float32 islands (MPC, head outputs)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
import torch
from hydra.utils import instantiate
from test_model_physvarmix import TINY
from train_helpers import train_config

from core.contract import InputSpec
from modules.batch import random_batch
from modules.lightning_module import PhysVarMixModule
from modules.mpc import MPCSmoother
from modules.physvarmix import PhysVarMix
from modules.summary import compose_model_config
from pipelines.closed_loop.policies import CausalWindowPolicy
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.simulator import Simulator
from pipelines.evaluation import evaluate
from pipelines.registry import load_checkpoint
from pipelines.tools.mpc_bench import random_references
from pipelines.training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# precision setting -> (trainer overrides, the autocast dtype it must run under). Lightning turns 16-mixed into
# bf16 on the CPU, so fp16 goes in as the precision plugin itself (fp16 autocast and a GradScaler, as on a GPU).
PRECISIONS = {
    "bf16-mixed": (["+trainer.precision=bf16-mixed"], torch.bfloat16),
    "16-mixed": (["+trainer.plugins=[{_target_:lightning.pytorch.plugins.precision.MixedPrecision,"
                  "precision:16-mixed,device:cpu}]"], torch.float16),
}
# bf16 keeps 8 bits of mantissa: the head's outputs stay within 3 % of their range, the weights within 0.005.
BF16_RELATIVE_TOLERANCE = 3e-2
BF16_PI_TOLERANCE = 5e-3


def record_autocast(monkeypatch, cls: type, name: str) -> list[torch.dtype | None]:
    """Wraps the method so that every call appends the CPU autocast dtype it runs under (None: autocast off)."""
    seen = []
    original = getattr(cls, name)

    def recording(self, *args, **kwargs):
        seen.append(torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else None)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(cls, name, recording)
    return seen


@pytest.mark.parametrize("precision", PRECISIONS)
def test_mixed_precision_trains_and_validates(shards, tmp_path, monkeypatch, precision):
    """Three training steps and a validation pass, every step under the precision's autocast, finite losses."""
    overrides, dtype = PRECISIONS[precision]
    seen = record_autocast(monkeypatch, PhysVarMixModule, "_step")
    train(train_config(shards, tmp_path, "logger=csv", "trainer.max_steps=3", "trainer.val_check_interval=3",
                       "trainer.log_every_n_steps=1", *overrides))
    assert len(seen) >= 4 and set(seen) == {dtype}  # 3 training steps, the sanity check and the validation
    (metrics,) = tmp_path.glob("csv/version_*/metrics.csv")  # the CSV logger's (train/* too), not metrics.csv
    logged = pd.read_csv(metrics)
    for column in ("train/loss", "val/loss", "val/min_ade"):
        values = logged[column].dropna()
        assert len(values) and np.isfinite(values).all(), column
    assert torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 3


def test_bf16_forward_matches_float32_within_tolerance():
    torch.manual_seed(0)
    model = instantiate(compose_model_config([*TINY, "nms.enabled=false"])).model.eval()
    batch = random_batch(model.inputs, 4, torch.Generator().manual_seed(0))
    with torch.no_grad():
        full = model(batch)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            half = model(batch)
    for name in ("mu", "log_var"):
        ours, reference = getattr(half.mixture, name), getattr(full.mixture, name)
        assert ours.dtype == torch.float32, name
        assert (ours - reference).abs().max() <= BF16_RELATIVE_TOLERANCE * reference.abs().max(), name
    assert (half.mixture.pi - full.mixture.pi).abs().max() <= BF16_PI_TOLERANCE
    assert half.states.dtype == half.references.dtype == torch.float32


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_the_mpc_solves_in_float32_under_autocast(dtype):
    """Autocast is off inside the smoother: the same references give bit-identical states."""
    smoother = MPCSmoother(iterations=3)
    reference, x0 = random_references(16, 15, smoother.config, torch.Generator().manual_seed(0))
    reference, x0 = reference.float(), x0.float()
    expected = smoother.smooth(reference, x0)
    with torch.autocast("cpu", dtype=dtype):
        states = smoother.smooth(reference, x0)
        low = smoother.smooth(reference.to(dtype), x0.to(dtype))  # low-precision inputs are cast up at entry
    assert torch.equal(states, expected)
    assert low.dtype == torch.float32 and torch.isfinite(low).all()


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_closed_loop_rollout_under_autocast(shards, checkpoint, monkeypatch, dtype):
    """The policy's model runs under the autocast it is given, and the rollout stays close to float32's."""
    scenes = [dataclasses.replace(s, end=12) for s in load_scenes(shards / "lyft" / "train", 20, 13, 0, None, 2)]
    model = load_checkpoint(checkpoint).model
    seen = record_autocast(monkeypatch, PhysVarMix, "step")
    simulator = Simulator(InputSpec())
    full = simulator.run(scenes, CausalWindowPolicy(model, 0.2), seed=0)
    half = simulator.run(scenes, CausalWindowPolicy(model, 0.2, autocast=lambda: torch.autocast("cpu", dtype=dtype)),
                         seed=0)
    assert seen and set(seen[: len(seen) // 2]) == {None} and set(seen[len(seen) // 2:]) == {dtype}
    drift = abs(half.sim_pose[..., :2] - full.sim_pose[..., :2]).max()
    assert drift < 1.0  # metres after 1.1 s of closed loop


def test_evaluate_reads_bf16_from_the_trainer_config(cfg_eval, checkpoint, tmp_path, monkeypatch):
    seen = record_autocast(monkeypatch, PhysVarMix, "step")
    evaluate(cfg_eval(tmp_path, "lyft", f"ckpt={checkpoint}", "simulation.horizon_s=1.0",
                      "+trainer.precision=bf16-mixed"))
    report = json.loads((tmp_path / "report.json").read_text())
    assert seen and set(seen) == {torch.bfloat16}
    assert report["l2_m"] > 0.0
