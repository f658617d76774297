"""Carrying the ring policy's MPC end state from step to step (issue 23 item 1): the first step starts from the
state rebuilt from the history, each later one from the previous executed smoothed state with its pose zeroed
(its own frame), and the pose executed is that state's, mapped into the world; without the MPC it is refused."""

from __future__ import annotations

import pytest
import torch
from hydra.utils import instantiate

from core.config import compose_config
from core.errors import InputError
from core.geometry import from_frame
from modules.ring_road.physvarmix_policy import current_state
from pipelines.ring_road.evaluation import closed_loop, start_histories


@pytest.fixture(scope="module")
def policy():
    cfg = compose_config("ring_road/main", ["ring_road/method=[physvarmix]"])
    return instantiate(cfg.methods.physvarmix.module).eval()


def test_each_step_after_the_first_starts_from_the_executed_state(policy, monkeypatch):
    seen, outputs = [], []
    forward = policy.forward

    def recording(history, radius, generator=None, x0=None):
        seen.append(None if x0 is None else x0.clone())
        out = forward(history, radius, generator, x0)
        outputs.append((history[:, -1].clone(), out.states[:, 0, 0].clone()))
        return out

    monkeypatch.setattr(policy, "forward", recording)
    history = start_histories(50.0, 4, 10, seed=3)
    with torch.no_grad():
        poses = closed_loop(policy.carried_state_step(torch.Generator().manual_seed(0)), history, 50.0, 3)
    assert seen[0] is None  # the first x0 is current_state's, as without carrying
    for step in (1, 2):
        previous = outputs[step - 1][1]
        assert torch.equal(seen[step][:, :3], torch.zeros_like(previous[:, :3]))
        assert torch.equal(seen[step][:, 3:], previous[:, 3:])
        assert not torch.allclose(seen[step], current_state(torch.cat([history, poses[:, 1:step + 1]], 1)[:, -10:]))
    for step, (origin, executed) in enumerate(outputs):
        assert torch.allclose(poses[:, step + 1], from_frame(executed[:, None, :3], origin)[:, 0])


def test_without_the_mpc_carrying_its_state_is_refused(policy, monkeypatch):
    monkeypatch.setattr(policy, "mpc_enabled", False)
    with pytest.raises(InputError, match="carrying the MPC's end state needs the MPC"):
        policy.carried_state_step()
