"""Open-loop prediction metrics (logged during training validation): ADE, FDE of the most probable
trajectory, minADE_K, minFDE_K, miss rate and Brier-minFDE, as one torchmetrics Metric with sum states."""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

NAMES = ("ade", "fde", "min_ade", "min_fde", "miss_rate", "brier_min_fde")


class OpenLoopMetrics(Metric):
    """Means over samples; FDE is taken at each sample's last valid future step, a miss is minFDE > 2 m
    (``miss_threshold``), Brier-minFDE adds (1 - p)^2 of the best-FDE trajectory."""

    full_state_update = False

    def __init__(self, miss_threshold: float = 2.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.miss_threshold = miss_threshold
        for name in NAMES:
            self.add_state(name, torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def per_sample(self, trajectories: Tensor, probs: Tensor, target: Tensor, mask: Tensor) -> dict[str, Tensor]:
        """trajectories [B, K, T, >=2], probs [B, K], target [B, T, >=2], mask bool [B, T] -> each metric [B]
        for the samples with at least one valid step (and ``valid`` [B])."""
        valid = mask.any(dim=1)
        err = (trajectories[..., :2] - target[:, None, :, :2]).norm(dim=-1)  # [B, K, T]
        steps = mask.sum(dim=1).clamp_min(1)
        ade = torch.where(mask[:, None], err, 0.0).sum(-1) / steps[:, None]
        last = (torch.arange(mask.shape[1], device=mask.device) * mask).argmax(dim=1)
        fde = err.gather(2, last[:, None, None].expand(-1, err.shape[1], 1))[..., 0]  # [B, K]
        probs = probs / probs.sum(dim=1, keepdim=True).clamp_min(1e-12)
        top = probs.argmax(dim=1, keepdim=True)
        best_fde, best = fde.min(dim=1)
        out = {"ade": ade.gather(1, top)[:, 0], "fde": fde.gather(1, top)[:, 0], "min_ade": ade.min(dim=1).values,
               "min_fde": best_fde, "miss_rate": (best_fde > self.miss_threshold).to(err.dtype),
               "brier_min_fde": best_fde + (1 - probs.gather(1, best[:, None])[:, 0]).square()}
        return {**out, "valid": valid}

    def update(self, trajectories: Tensor, probs: Tensor, target: Tensor, mask: Tensor) -> None:
        values = self.per_sample(trajectories.detach(), probs.detach(), target, mask)
        valid = values.pop("valid")
        for name, value in values.items():
            setattr(self, name, getattr(self, name) + value[valid].double().sum())
        self.count += valid.sum()

    def compute(self) -> dict[str, Tensor]:
        return {name: getattr(self, name) / self.count.clamp_min(1.0) for name in NAMES}
