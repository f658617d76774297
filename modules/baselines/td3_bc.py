"""TD3+BC (Fujimoto and Gu, *A Minimalist Approach to Offline Reinforcement Learning*, 2021; docs/baselines.md):
offline RL on the shards' transitions (``modules/baselines/td3_reward.py``: s at t - 0.2 s, the logged future as
the action, s' at t, a reward from the logs), in training a share of them replaced by perturbed starts with
BC-perturb's refit or a noisy action (``model.transitions``; the noisy rows train the critics only).

- State: the scene of a frame in the ego's frame with the ego's velocity (``ego_mode: full``), every feature
  channel normalised by its mean and std over the valid entries of the first training batches (``StateNormaliser``,
  buffers: in the checkpoint).
- Action: the 15 x (x, y, yaw) plan in BC-perturb's per-step units (``step_scale``); the executed plan is the
  actor's trajectory, as BC-perturb's.
- Actor: BC-perturb's network (``SceneEncoder`` -> ego token -> MLP); twin critics: a second ``SceneEncoder`` whose
  ego token, with the action, feeds two MLPs (256, 256). Target copies of both follow by Polyak averaging.
- TD3: clipped double-Q targets with target policy smoothing, the actor and the targets updated every
  ``policy_freq`` critic updates; the actor maximises lambda Q1(s, pi(s)) - (pi(s) - a)^2 with
  lambda = alpha / mean |Q1(s, pi(s))| (no gradient through lambda).
"""

from __future__ import annotations

import copy
import math
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from lightning.pytorch.strategies import DDPStrategy
from torch import Tensor, nn

from core.contract import InputSpec
from core.errors import InputError
from modules.baselines.bc_perturb import BCPerturb, TrajectoryOutput
from modules.baselines.td3_reward import (
    CATEGORY_COLUMN,
    RewardConfig,
    TransitionConfig,
    Transitions,
    transitions,
)
from modules.batch import SCENE_KEYS, PhysVarMixBatch
from modules.planning_module import PlanningModule, lr_factor
from modules.scene_encoder import SceneEncoder, TransformerSpec

# The normalised scene inputs and the key of the feature's valid-entry mask besides the entity mask.
NORMALISED = ("ego", "agents", "lanes", "crosswalks")
CONSTANT_STD = 1e-4  # a channel whose std over the estimate is below this (a flag, a constant) passes unchanged
# torch's warning when a scheduler steps before its optimizer first did: harmless for the actor's, whose factor
# counts batches (its first update, at batch policy_freq, gets that batch's factor, as intended).
SCHEDULER_BEFORE_STEP = "Detected call of `lr_scheduler.step()` before `optimizer.step()`"


@dataclass(frozen=True)
class TD3Config:
    """TD3's and TD3+BC's settings (the model config's ``td3`` section); the defaults are the papers'."""

    discount: float = 0.99
    tau: float = 0.005  # target networks: theta' <- tau theta + (1 - tau) theta'
    policy_noise: float = 0.2  # target policy smoothing, in the action's normalised units
    noise_clip: float = 0.5
    policy_freq: int = 2  # the actor and the targets are updated every policy_freq critic updates
    alpha: float = 2.5  # TD3+BC's lambda = alpha / mean |Q|
    bc_loss: str = "mse"  # the BC term: TD3+BC's squared error, or "l1" (BC-perturb's loss in the same units)


def valid_entries(frame: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """bool masks of the entries (all but the channel axis) of each normalised input that hold data: the ego of
    every frame, an agent's seen history frames, the valid points of valid lanes and crosswalks."""
    return {"ego": torch.ones(frame["ego"].shape[:-1], dtype=torch.bool, device=frame["ego"].device),
            "agents": frame["agents_mask"][..., None] & (frame["agents"][..., CATEGORY_COLUMN] > 0),
            "lanes": frame["lanes_mask"][..., None] & frame["lanes_point_mask"],
            "crosswalks": frame["crosswalks_mask"][..., None] & frame["crosswalks_point_mask"]}


class StateNormaliser(nn.Module):
    """TD3+BC's state normalisation for a scene: (x - mean) / std per channel of each input, on the entries that
    hold data (padding stays 0, so the encoders' masks and zero padding keep their meaning). The statistics are
    buffers, estimated once at fit start (``fit``) and saved in the checkpoint; a channel constant over the
    estimate (the ego's own pose in its frame, the valid flags) passes unchanged."""

    def __init__(self, spec: InputSpec) -> None:
        super().__init__()
        widths = {"ego": spec.ego_dim, "agents": spec.agent_feat_dim, "lanes": spec.lane_feat_dim,
                  "crosswalks": spec.cross_feat_dim}
        for name, width in widths.items():
            self.register_buffer(f"{name}_mean", torch.zeros(width))
            self.register_buffer(f"{name}_std", torch.ones(width))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    @staticmethod
    def statistics(batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Per input [3, C] float64: the count, sum and sum of squares per channel over the valid entries of the
        batch's valid frames (scene keys [B, L, ...])."""
        masks = valid_entries(batch)
        out = {}
        for name in NORMALISED:
            frame = batch["frame_mask"].reshape(batch["frame_mask"].shape + (1,) * (masks[name].ndim - 2))
            x = batch[name].double()[masks[name] & frame]  # [entries, C]
            out[name] = torch.stack([torch.full_like(x[0], len(x)) if len(x) else x.new_zeros(x.shape[-1]),
                                     x.sum(0), x.square().sum(0)])
        return out

    def fit(self, sums: Mapping[str, Tensor]) -> None:
        """Sets mean and std from summed ``statistics``."""
        for name in NORMALISED:
            count, total, squares = sums[name]
            n = count.clamp_min(1)
            mean = total / n
            std = (squares / n - mean.square()).clamp_min(0).sqrt()
            constant = std < CONSTANT_STD
            getattr(self, f"{name}_mean").copy_(torch.where(constant, 0.0, mean))
            getattr(self, f"{name}_std").copy_(torch.where(constant, 1.0, std))
        self.fitted.fill_(True)

    def forward(self, frame: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The scene inputs of one frame (SCENE_KEYS without a frame axis) with the features normalised."""
        masks = valid_entries(frame)
        out = dict(frame)
        for name in NORMALISED:
            normalised = (frame[name] - getattr(self, f"{name}_mean")) / getattr(self, f"{name}_std")
            out[name] = torch.where(masks[name][..., None], normalised, frame[name])
        return out


def q_network(in_dim: int, hidden_dim: int) -> nn.Sequential:
    """TD3's critic MLP: two hidden ReLU layers -> one value."""
    return nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim), nn.ReLU(),
                         nn.Linear(hidden_dim, 1))


class TwinCritic(nn.Module):
    """Q1, Q2 (s, a): one scene encoder for the state (its ego token), shared by two MLPs on [token, action]."""

    def __init__(self, transformer: TransformerSpec, inputs: InputSpec, encoder: Mapping[str, Any],
                 hidden_dim: int) -> None:
        super().__init__()
        self.scene_encoder = SceneEncoder.from_spec(transformer, inputs, **encoder)
        in_dim = transformer.d_model + inputs.future_steps * 3
        self.q1, self.q2 = q_network(in_dim, hidden_dim), q_network(in_dim, hidden_dim)

    def embed(self, state: Mapping[str, Tensor]) -> Tensor:
        return self.scene_encoder(**state)

    def values(self, h: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """(Q1 [N], Q2 [N]) of state embeddings h [N, d] and normalised actions [N, T, 3]."""
        x = torch.cat([h, action.flatten(1)], dim=-1)
        return self.q1(x)[:, 0], self.q2(x)[:, 0]


# The ego input's velocity channels (``ego_mode: full``: x, y, cos yaw, sin yaw, vx, vy, 1).
EGO_VELOCITY = slice(4, 6)


def policy_action(actor: BCPerturb, state: Mapping[str, Tensor], ego_velocity: bool = True) -> Tensor:
    """The actor's action [N, T, 3] in normalised (per-step scaled) units for a normalised state; without
    ``ego_velocity`` the actor's view of the ego's velocity is zeroed (a constant input it cannot use)."""
    if not ego_velocity:
        ego = state["ego"].clone()
        ego[..., EGO_VELOCITY] = 0.0
        state = {**state, "ego": ego}
    h = actor.scene_encoder(**state)
    return actor.head(h).view(len(h), -1, 3)


class TD3BC(nn.Module):
    """The state normaliser, the actor (BC-perturb's network on one frame) and the twin critics. ``forward`` is
    the policy: the actor's trajectory from the newest frame of a batch, as BC-perturb's output."""

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 head: Mapping[str, Any], critic: Mapping[str, Any], actor_ego_velocity: bool = True) -> None:
        super().__init__()
        # Whether the actor sees the ego's velocity (the critics always do: the state is Markov for them);
        # without it the actor plans from the scene and the ego's pose, as BC-perturb (docs/baselines.md).
        self.actor_ego_velocity = actor_ego_velocity
        self.inputs = InputSpec(**inputs)
        if self.inputs.causal_len != 2:
            raise InputError(f"TD3+BC trains on transitions of 2 frames: model.inputs.causal_len must be 2, got "
                             f"{self.inputs.causal_len}")
        self.normaliser = StateNormaliser(self.inputs)
        self.actor = BCPerturb({**inputs, "causal_len": 1}, transformer, encoder, head)  # one frame at a time
        self.critic = TwinCritic(self.actor.transformer, self.inputs, encoder, int(critic["hidden_dim"]))

    def act(self, actor: BCPerturb, state: Mapping[str, Tensor]) -> Tensor:
        """``policy_action`` of ``actor`` (this model's or its target copy) with this model's view of the ego."""
        return policy_action(actor, state, self.actor_ego_velocity)

    @property
    def scale(self) -> Tensor:
        """[T, 3]: the action's units (BC-perturb's ``step_scale``)."""
        return self.actor.scale

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> TrajectoryOutput:
        state = self.normaliser({key: batch[key][:, -1] for key in SCENE_KEYS})
        trajectory = self.act(self.actor, state) * self.scale
        return TrajectoryOutput(trajectory[:, None], trajectory.new_ones(len(trajectory), 1))


def masked_mean(values: Tensor, valid: Tensor) -> Tensor:
    """The mean of values [N] over the valid rows (0 without any)."""
    weight = valid.to(values.dtype)
    return (values * weight).sum() / weight.sum().clamp_min(1.0)


def smoothed_action(action: Tensor, noise_std: float, noise_clip: float) -> Tensor:
    """TD3's target policy smoothing: the action plus Gaussian noise clipped at +-noise_clip (no action bounds:
    the plan's normalised units are unbounded)."""
    return action + (torch.randn_like(action) * noise_std).clamp(-noise_clip, noise_clip)


def critic_target(reward: Tensor, done: Tensor, q1_next: Tensor, q2_next: Tensor, discount: float) -> Tensor:
    """y = r + gamma (1 - done) min(Q1', Q2') (clipped double Q-learning)."""
    return reward + discount * (1.0 - done) * torch.minimum(q1_next, q2_next)


def actor_objective(q_pi: Tensor, pi: Tensor, action: Tensor, valid: Tensor, alpha: float,
                    bc_loss: str = "mse") -> dict[str, Tensor]:
    """TD3+BC's actor loss -lambda mean Q1(s, pi(s)) + mean (pi(s) - a)^2 over the valid rows (``bc_loss="l1"``:
    mean |pi(s) - a|), lambda = alpha / mean |Q1(s, pi(s))| without gradient; q_pi [N], pi and action [N, T, 3]
    (normalised units)."""
    lam = alpha / masked_mean(q_pi.abs(), valid).detach().clamp_min(1e-6)
    error = pi - action
    bc = masked_mean((error.square() if bc_loss == "mse" else error.abs()).flatten(1).mean(dim=1), valid)
    return {"actor_loss": -lam * masked_mean(q_pi, valid) + bc, "bc": bc, "lambda": lam,
            "q_pi": masked_mean(q_pi.detach(), valid)}


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta' <- tau theta + (1 - tau) theta' for every parameter (Polyak averaging)."""
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.lerp_(s, tau)


class TD3BCModule(PlanningModule):
    """Built from conf/model/td3_bc.yaml. Manual optimisation: per batch one critic update (Adam), and every
    ``td3.policy_freq``-th an actor update (Adam) and the targets' soft update. ``trainer.global_step`` counts
    batches (the critic's steps only; the actor steps through the strategy directly). PlanningModule's
    non-finite skipping (a non-finite critic or actor loss skips that update, counted), open-loop validation (of
    the actor's trajectory) and checkpoint policy name apply; its AdamW is replaced by the two Adams, each with
    its learning-rate factor (``optim``: TD3's constant 3e-4 at paper size)."""

    policy = "td3_bc"

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 head: Mapping[str, Any], critic: Mapping[str, Any], td3: Mapping[str, Any],
                 reward: Mapping[str, Any], footprint: Mapping[str, Any], normalise: Mapping[str, Any],
                 optim: Mapping[str, Any], max_nonfinite_in_a_row: int = 20,
                 transitions: Mapping[str, Any] | None = None, actor_ego_velocity: bool = True) -> None:
        super().__init__(optim, max_nonfinite_in_a_row)
        self.save_hyperparameters()
        self.automatic_optimization = False
        self.model = TD3BC(inputs, transformer, encoder, head, critic, actor_ego_velocity)
        # The target networks: not part of the policy (self.model), not trainable, in the checkpoint.
        self.target_actor = copy.deepcopy(self.model.actor).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.model.critic).requires_grad_(False)
        try:
            self.td3 = TD3Config(**td3)
        except TypeError as err:
            raise InputError(f"model.td3: {err}") from None
        if self.td3.policy_freq < 1:
            raise InputError(f"model.td3.policy_freq must be >= 1, got {self.td3.policy_freq}")
        if self.td3.bc_loss not in ("mse", "l1"):
            raise InputError(f"model.td3.bc_loss must be mse or l1, got {self.td3.bc_loss!r}")
        self.reward = RewardConfig.from_config(reward, footprint)
        # The training transitions' perturbed share (td3_reward.TransitionConfig; None: the logged ones only,
        # as a checkpoint from before the setting); validation scores the logged transitions.
        self.transition_cfg = TransitionConfig.from_config(transitions)
        self.normalise_batches = int(normalise["batches"])
        self.register_buffer("critic_updates", torch.zeros((), dtype=torch.long))  # resumes the actor's cadence

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> TrajectoryOutput:
        return self.model(batch, generator)

    # --- the losses -------------------------------------------------------------------------------------------
    def critic_terms(self, tr: Transitions, state: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The critics' TD loss (Q1 - y)^2 + (Q2 - y)^2 over the valid transitions, y from the target networks."""
        action = tr.action / self.model.scale
        # The targets always evaluate without dropout (their values are the regression targets); set here, since
        # Lightning restores each submodule's mode from the one it had at fit start.
        self.target_actor.eval()
        self.target_critic.eval()
        with torch.no_grad():
            next_state = self.model.normaliser(tr.next_state)
            next_action = smoothed_action(self.model.act(self.target_actor, next_state), self.td3.policy_noise,
                                          self.td3.noise_clip)
            q1_next, q2_next = self.target_critic.values(self.target_critic.embed(next_state), next_action)
            y = critic_target(tr.reward, tr.done, q1_next, q2_next, self.td3.discount)
        q1, q2 = self.model.critic.values(self.model.critic.embed(state), action)
        loss = masked_mean((q1 - y).square(), tr.valid) + masked_mean((q2 - y).square(), tr.valid)
        out = {"critic_loss": loss, "q1": masked_mean(q1.detach(), tr.valid), "target_q": masked_mean(y, tr.valid),
               "reward": masked_mean(tr.reward, tr.valid),
               **{name: masked_mean(value, tr.valid) for name, value in tr.terms.items()}}
        if tr.kind is not None:  # the share of perturbed (refit or noisy) rows among the valid ones
            out["perturbed"] = masked_mean((tr.kind > 0).to(tr.reward.dtype), tr.valid)
        return out

    def actor_terms(self, tr: Transitions, state: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """TD3+BC's actor loss on the current critic (its state embedding without gradient: only the action's
        path reaches the actor)."""
        pi = self.model.act(self.model.actor, state)
        with torch.no_grad():
            h = self.model.critic.embed(state)
        q_pi, _ = self.model.critic.values(h, pi)
        return actor_objective(q_pi, pi, tr.action / self.model.scale, tr.demonstrated, self.td3.alpha,
                               self.td3.bc_loss)

    def _step(self, batch: PhysVarMixBatch, stage: str) -> tuple[Tensor, TrajectoryOutput]:
        """Validation: both losses without updates; ``loss`` is the actor's (the policy's objective)."""
        tr = transitions(batch, self.reward)
        state = self.model.normaliser(tr.state)
        terms = {**self.critic_terms(tr, state), **self.actor_terms(tr, state)}
        terms["loss"] = terms["actor_loss"]
        self.log_terms(terms, stage, batch)
        return terms["loss"], self.model(batch)

    # --- training ---------------------------------------------------------------------------------------------
    def training_step(self, batch: PhysVarMixBatch, batch_idx: int) -> None:
        critic_opt, actor_opt = self.optimizers()
        tr = transitions(batch, self.reward, self.transition_cfg)
        state = self.model.normaliser(tr.state)
        terms = self.critic_terms(tr, state)
        finite = self.finite_everywhere(terms["critic_loss"])
        critic_opt.zero_grad(set_to_none=True)
        if finite:
            self.manual_backward(terms["critic_loss"])
        critic_opt.step()  # without gradients (a skipped step) Adam changes nothing; counted: global_step = batches
        if finite:
            self.critic_updates += 1
            if int(self.critic_updates) % self.td3.policy_freq == 0:
                actor = self.actor_terms(tr, state)
                terms.update(actor)
                finite = self.finite_everywhere(actor["actor_loss"])
                if finite:
                    actor_opt.zero_grad(set_to_none=True)
                    self.manual_backward(actor["actor_loss"])
                    self.trainer.strategy.optimizer_step(actor_opt.optimizer, closure=lambda: None, model=self)
                    soft_update(self.target_actor, self.model.actor, self.td3.tau)
                    soft_update(self.target_critic, self.model.critic, self.td3.tau)
        self.count_step(finite, batch, batch_idx)
        with warnings.catch_warnings():  # the actor's factor follows the batches, stepped before its first update
            warnings.filterwarnings("ignore", message=re.escape(SCHEDULER_BEFORE_STEP), category=UserWarning)
            for scheduler in self.lr_schedulers():
                scheduler.step()
        self.log_terms(terms, "train", batch)

    def configure_optimizers(self) -> tuple[list[torch.optim.Optimizer], list[dict[str, Any]]]:
        """Adam for the critics, Adam for the actor (TD3's), each with ``PlanningModule``'s per-step factor."""
        total = self.trainer.estimated_stepping_batches if self._trainer is not None else 1
        total = int(total) if math.isfinite(total) else 1
        factor = lr_factor(self.optim.get("schedule", "constant"), int(self.optim.get("warmup_steps", 0)), total,
                           float(self.optim.get("min_lr_ratio", 0.0)))
        optimizers = [torch.optim.Adam(part.parameters(), lr=self.optim["lr"],
                                       weight_decay=self.optim.get("weight_decay", 0.0))
                      for part in (self.model.critic, self.model.actor)]
        schedulers = [{"scheduler": torch.optim.lr_scheduler.LambdaLR(o, factor), "interval": "step"}
                      for o in optimizers]
        return optimizers, schedulers

    def on_fit_start(self) -> None:
        """The state statistics from the first ``normalise.batches`` training batches (all ranks' together), once:
        a resumed run has them from its checkpoint."""
        strategy = self.trainer.strategy
        if isinstance(strategy, DDPStrategy) and not strategy._ddp_kwargs.get("find_unused_parameters", False):
            raise InputError("TD3+BC updates the actor and the critics in separate backward passes: a DDP run "
                             "needs trainer.strategy.find_unused_parameters=true")
        if bool(self.model.normaliser.fitted):
            return
        if self.trainer.datamodule is None:
            raise InputError("TD3+BC estimates its state normalisation from the datamodule's training batches: "
                             "fit it with a datamodule")
        sums: dict[str, Tensor] = {}
        for _, batch in zip(range(self.normalise_batches), self.trainer.datamodule.train_dataloader(), strict=False):
            for name, value in StateNormaliser.statistics(batch).items():
                sums[name] = sums.get(name, 0) + value.to(self.device)
        if not sums:
            raise InputError("TD3+BC's state normalisation found no training batch")
        sums = {name: strategy.reduce(value, reduce_op="sum") for name, value in sums.items()}
        self.model.normaliser.fit(sums)
