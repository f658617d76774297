"""The ring policy's MPC fed a perfect reference in closed loop (issue 23, item 1): pure pursuit (10 m look-ahead)
gives the next pose, PhysVarMixRingPolicy.smooth tracks it at the MPC's dt, the ring's unroll executes the first
smoothed pose. If the MPC as configured could not follow a reference that leads back to the circle, no training
could; it does: within 0.01 m on the circle and 0.11 m mean from a +0.5 m / +0.3 rad start, while the reference
itself executed directly gives 0.0000 / 0.102 m."""

from __future__ import annotations

import pytest
import torch
from hydra.utils import instantiate

from core.config import compose_config
from core.geometry import from_frame, to_frame
from modules.ring_road.physvarmix_policy import current_state
from modules.ring_road.ring import drift_off_circle, pure_pursuit
from pipelines.ring_road.evaluation import closed_loop, radius_errors, start_histories

RADIUS, LOOKAHEAD, STARTS = 50.0, 10.0, 20


@pytest.fixture(scope="module")
def policy():
    cfg = compose_config("ring_road/main", ["ring_road/method=[physvarmix]"])
    return instantiate(cfg.methods.physvarmix.module).eval()


def tracked(policy, history: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """The next world pose: pure pursuit's pose as the one reference step, through the policy's MPC."""
    reference = to_frame(pure_pursuit(history[:, -1], radius, LOOKAHEAD)[:, None], history[:, -1])[:, None]
    states = policy.smooth(reference, current_state(history))
    return from_frame(states[:, 0, :1, :3], history[:, -1])[:, 0]


def mean_error(step, history: torch.Tensor) -> float:
    with torch.no_grad():
        poses = closed_loop(step, history, RADIUS, 100)
    return float(radius_errors(poses, RADIUS, 2.0)["mean_abs_error"].mean())


def test_the_mpc_tracks_a_perfect_reference_around_the_ring(policy):
    on_circle = start_histories(RADIUS, STARTS, 10, seed=1)
    offset = drift_off_circle(on_circle, torch.full((STARTS,), 0.5), torch.full((STARTS,), 0.3))
    through_mpc = lambda history, radius: tracked(policy, history, radius)  # noqa: E731
    direct = lambda history, radius: pure_pursuit(history[:, -1], radius, LOOKAHEAD)  # noqa: E731
    assert mean_error(through_mpc, on_circle) <= 0.01
    assert mean_error(direct, on_circle) <= 1e-4
    with_mpc, without = mean_error(through_mpc, offset), mean_error(direct, offset)
    assert with_mpc <= 0.11
    assert without == pytest.approx(0.102, abs=2e-3)  # the reference's own recovery (pure pursuit alone)
    assert with_mpc - without < 0.01  # the MPC adds under a centimetre to the recovery
