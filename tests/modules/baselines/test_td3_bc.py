"""The TD3+BC baseline: the actor loss, the critic target and the soft update against independent transcriptions,
the delayed actor update in a real Lightning loop, the reward on hand-built cases (collisions against shapely),
the transitions of a real sample against the log, the state normalisation against numpy; trained a few steps on
both samples, its checkpoint evaluated closed and open loop, the renders, its configs and Table 1's count."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import baseline_checks as checks
import lightning as L
import numpy as np
import pytest
import shapely
import torch
from hydra.utils import instantiate
from lightning.pytorch.strategies import DDPStrategy, SingleDeviceStrategy
from omegaconf import OmegaConf
from torch.utils.data import DataLoader
from torch.utils.data.dataloader import default_collate
from train_helpers import TINY_BASELINES

from core.config import compose_config
from core.contract import input_spec
from core.errors import InputError
from core.scene import frames_per_future_step
from modules.baselines.td3_bc import (
    StateNormaliser,
    TD3BCModule,
    actor_objective,
    critic_target,
    policy_action,
    smoothed_action,
    soft_update,
)
from modules.baselines.td3_reward import (
    LOGGED,
    NOISY,
    PERTURBED,
    RewardConfig,
    TransitionConfig,
    action_reward,
    transitions,
)
from modules.batch import SCENE_KEYS, random_batch
from modules.lightning_module import read_checkpoint
from pipelines.closed_loop.scenes import load_scenes
from pipelines.features import build_sample

pytestmark = pytest.mark.usefixtures("one_torch_thread")

LYFT = RewardConfig(ego_length=4.87, ego_width=1.85)


@pytest.fixture(scope="module")
def td3_checkpoints(cfg_train, tmp_path_factory) -> dict[str, Path]:
    """TD3+BC's tiny model trained 3 steps on each sample: dataset -> last.ckpt."""
    return checks.train_tiny(cfg_train, tmp_path_factory, "td3_bc")


def tiny_module(*overrides: str) -> TD3BCModule:
    return instantiate(compose_config("train", [*TINY_BASELINES["td3_bc"], *overrides]).model, _convert_="all")


def full_batch(module: TD3BCModule, size: int, seed: int) -> dict[str, torch.Tensor]:
    """A random two-frame batch whose transitions are all valid."""
    batch = random_batch(module.model.inputs, size, torch.Generator().manual_seed(seed), per_position=True)
    for key in ("frame_mask", "frame_target_mask", "target_mask"):
        batch[key][:] = True
    return batch


# --- the TD3+BC losses ---------------------------------------------------------------------------------------------
def test_the_actor_loss_is_td3_bc_s_formula_and_lambda_carries_no_gradient():
    rng = np.random.default_rng(0)
    n, steps = 5, 4
    valid = np.array([True, True, False, True, True])
    pi, action = rng.normal(size=(n, steps, 3)), rng.normal(size=(n, steps, 3))
    w = rng.normal(size=steps * 3)  # a linear critic Q1(s, a) = w . a + c
    q = pi.reshape(n, -1) @ w + np.array([3.0, -1.0, 50.0, 2.0, 0.5])
    rows = valid.sum()
    lam = 2.5 / np.abs(q[valid]).mean()
    expected = -lam * q[valid].mean() + ((pi - action) ** 2)[valid].mean()
    pi_t = torch.tensor(pi, requires_grad=True)
    q_t = pi_t.flatten(1) @ torch.tensor(w) + torch.tensor(q - pi.reshape(n, -1) @ w)
    terms = actor_objective(q_t, pi_t, torch.tensor(action), torch.tensor(valid), alpha=2.5)
    assert float(terms["actor_loss"].detach()) == pytest.approx(expected, rel=1e-12)
    assert float(terms["lambda"]) == pytest.approx(lam, rel=1e-12)
    terms["actor_loss"].backward()
    # d/d pi: -lambda w / rows (lambda held constant) + 2 (pi - a) / (rows x T x 3), on the valid rows only
    grad = (-lam * w / rows)[None].reshape(1, steps, 3) + 2 * (pi - action) / (rows * steps * 3)
    np.testing.assert_allclose(pi_t.grad.numpy()[valid], grad[valid], rtol=1e-10)
    np.testing.assert_allclose(pi_t.grad.numpy()[~valid], 0.0)


def test_the_l1_bc_term_is_the_mean_absolute_error_and_a_bad_choice_is_one_line():
    rng = np.random.default_rng(1)
    valid = np.array([True, False, True])
    pi, action = rng.normal(size=(3, 4, 3)), rng.normal(size=(3, 4, 3))
    terms = actor_objective(torch.zeros(3), torch.tensor(pi), torch.tensor(action), torch.tensor(valid), alpha=0.0,
                            bc_loss="l1")
    assert float(terms["bc"]) == pytest.approx(np.abs(pi - action)[valid].mean(), rel=1e-12)
    settings = OmegaConf.to_container(compose_config("train", [*TINY_BASELINES["td3_bc"],
                                                                "model.td3.bc_loss=huber"]).model, resolve=True)
    settings.pop("_target_")
    with pytest.raises(InputError, match="model.td3.bc_loss must be mse or l1, got 'huber'"):
        TD3BCModule(**settings)  # the module itself, not Hydra's wrapping of its error


def test_the_critic_target_is_clipped_double_q_with_the_discount_and_done():
    r, done = np.array([1.0, -10.0, 2.0]), np.array([0.0, 1.0, 0.0])
    q1, q2 = np.array([5.0, 7.0, -1.0]), np.array([6.0, 3.0, -4.0])
    expected = [1.0 + 0.99 * 5.0, -10.0, 2.0 + 0.99 * -4.0]
    got = critic_target(*(torch.tensor(v) for v in (r, done, q1, q2)), discount=0.99)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


def test_target_policy_smoothing_is_gaussian_noise_clipped():
    torch.manual_seed(0)
    noise = smoothed_action(torch.zeros(200_000), 0.2, 0.5)
    assert float(noise.abs().max()) == 0.5
    assert float((noise.abs() == 0.5).float().mean()) == pytest.approx(math.erfc(2.5 / math.sqrt(2)), abs=1e-3)
    # inside the clip: N(0, 0.2^2) truncated at c = 2.5 sigma, std 0.2 sqrt(1 - 2 c phi(c) / (2 Phi(c) - 1))
    inner = noise[noise.abs() < 0.5]
    c = 2.5
    phi, mass = math.exp(-c * c / 2) / math.sqrt(2 * math.pi), math.erf(c / math.sqrt(2))
    assert float(inner.std()) == pytest.approx(0.2 * math.sqrt(1 - 2 * c * phi / mass), rel=0.01)


def test_the_critics_regress_on_the_target_networks_value_of_s_prime():
    """critic_terms: y from the target actor and critics on s' (policy noise 0), the loss (Q1 - y)^2 + (Q2 - y)^2;
    the online networks do not enter y."""
    module = tiny_module("model.td3.policy_noise=0.0").eval()
    batch = full_batch(module, 6, 0)
    tr = transitions(batch, module.reward)
    tr.done[:2] = 1.0
    state = module.model.normaliser(tr.state)
    with torch.no_grad():
        for p in module.target_critic.parameters():  # targets that differ from the online critic
            p.add_(0.05 * torch.randn_like(p))
        terms = module.critic_terms(tr, state)
        nxt = module.model.normaliser(tr.next_state)
        q1n, q2n = module.target_critic.values(module.target_critic.embed(nxt), policy_action(module.target_actor, nxt))
        y = tr.reward.numpy() + 0.99 * (1 - tr.done.numpy()) * np.minimum(q1n.numpy(), q2n.numpy())
        q1, q2 = module.model.critic.values(module.model.critic.embed(state), tr.action / module.model.scale)
    assert float(terms["target_q"]) == pytest.approx(y.mean(), rel=1e-5)
    expected = ((q1.numpy() - y) ** 2).mean() + ((q2.numpy() - y) ** 2).mean()
    assert float(terms["critic_loss"]) == pytest.approx(expected, rel=1e-5)


def test_the_soft_update_is_polyak_averaging():
    torch.manual_seed(0)
    source, target = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = [p.detach().clone().numpy() for p in target.parameters()]
    soft_update(target, source, 0.005)
    for b, s, t in zip(before, source.parameters(), target.parameters(), strict=True):
        np.testing.assert_allclose(t.detach().numpy(), 0.005 * s.detach().numpy() + 0.995 * b, rtol=1e-6)


class _Batches(L.LightningDataModule):
    def __init__(self, batches: list[dict]) -> None:
        super().__init__()
        self.batches = batches

    def train_dataloader(self) -> DataLoader:
        return DataLoader(self.batches, batch_size=None)


class _Snapshots(L.Callback):
    """The flat weights of the actor, the critics and the target actor after every training batch."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        def flat(m):
            return torch.cat([p.detach().flatten() for p in m.parameters()]).clone()
        self.rows.append({"actor": flat(module.model.actor), "critic": flat(module.model.critic),
                          "target_actor": flat(module.target_actor), "target_critic": flat(module.target_critic),
                          "targets_eval": not module.target_actor.training and not module.target_critic.training,
                          "global_step": trainer.global_step})


def test_the_actor_and_the_targets_update_every_second_critic_update_and_global_step_counts_batches():
    module = tiny_module()
    initial = {"actor": torch.cat([p.detach().flatten() for p in module.model.actor.parameters()]).clone()}
    snapshots = _Snapshots()
    trainer = L.Trainer(accelerator="cpu", max_steps=4, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                        callbacks=[snapshots])
    trainer.fit(module, datamodule=_Batches([full_batch(module, 4, seed) for seed in range(4)]))
    rows = snapshots.rows
    assert [r["global_step"] for r in rows] == [1, 2, 3, 4] and trainer.global_step == 4
    assert int(module.critic_updates) == 4 and all(r["targets_eval"] for r in rows)
    previous = {**initial, "critic": None, "target_actor": initial["actor"], "target_critic": None}
    for i, row in enumerate(rows):
        actor_step = i % 2 == 1
        assert (not torch.equal(row["actor"], previous["actor"])) == actor_step, i
        assert (not torch.equal(row["target_actor"], previous["target_actor"])) == actor_step, i
        if previous["critic"] is not None:
            assert not torch.equal(row["critic"], previous["critic"]), i
            assert (not torch.equal(row["target_critic"], previous["target_critic"])) == actor_step, i
        previous = row
    assert bool(module.model.normaliser.fitted)


def test_a_non_finite_critic_loss_skips_the_batch_and_is_counted_but_the_step_still_counts():
    module = tiny_module()
    batches = [full_batch(module, 4, seed) for seed in range(3)]
    batches[1]["frame_target"][:, 0] = float("nan")  # the action, hence Q(s, a), is NaN
    snapshots = _Snapshots()
    trainer = L.Trainer(accelerator="cpu", max_steps=3, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                        callbacks=[snapshots])
    trainer.fit(module, datamodule=_Batches(batches))
    assert trainer.global_step == 3 and module.nonfinite_total == 1 and int(module.critic_updates) == 2
    assert torch.equal(snapshots.rows[1]["critic"], snapshots.rows[0]["critic"])  # batch 1 changed nothing
    assert not torch.equal(snapshots.rows[2]["actor"], snapshots.rows[1]["actor"])  # the 2nd update's actor step


# --- the reward ----------------------------------------------------------------------------------------------------
def agents_at(boxes: list[tuple[float, float, float, int]], count: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Agents [1, count, 2, 7] seen now at (x, y, yaw, category) in the next state's frame, and their mask."""
    agents, mask = torch.zeros(1, count, 2, 7), torch.zeros(1, count, dtype=torch.bool)
    for i, (x, y, yaw, category) in enumerate(boxes):
        agents[0, i, -1] = torch.tensor([x, y, math.cos(yaw), math.sin(yaw), 0.0, 0.0, category + 1.0])
        mask[0, i] = True
    return agents, mask


def reward_of(first: tuple[float, float, float], path: list[tuple[float, float]], next_frame, boxes=(), cfg=LYFT):
    action = torch.zeros(1, 3, 3)
    action[0, 0] = torch.tensor(first)
    agents, mask = agents_at(list(boxes))
    reward, collided, terms = action_reward(action.double(), torch.zeros(1, 2, dtype=torch.float64),
                                            torch.tensor([path], dtype=torch.float64),
                                            torch.tensor([next_frame], dtype=torch.float64), agents.double(),
                                            mask, cfg)
    return float(reward[0]), bool(collided[0]), {k: float(v[0]) for k, v in terms.items()}


STRAIGHT = [(2.0, 0.0), (4.0, 0.0), (6.0, 0.0)]


def test_the_logged_step_earns_its_progress():
    assert reward_of((2.0, 0.0, 0.0), STRAIGHT, (2.0, 0.0, 0.0))[0] == pytest.approx(2.0)


def test_progress_is_the_projection_on_the_route_and_off_route_beyond_2_m_is_penalised():
    reward, _, terms = reward_of((1.5, 1.9, 0.0), STRAIGHT, (2.0, 0.0, 0.0))
    assert (terms["progress_m"], terms["offroute"], reward) == (pytest.approx(1.5), 0.0, pytest.approx(1.5))
    reward, _, terms = reward_of((1.5, -2.1, 0.0), STRAIGHT, (2.0, 0.0, 0.0))
    assert (terms["progress_m"], terms["offroute"], reward) == (pytest.approx(1.5), 1.0, pytest.approx(1.5 - 2.0))
    corner = [(2.0, 0.0), (2.0, 2.0), (2.0, 4.0)]  # a left turn: the point beside the second segment
    reward, _, terms = reward_of((2.5, 1.0, 0.0), corner, (2.0, 0.0, 0.0))
    assert terms["progress_m"] == pytest.approx(3.0) and terms["offroute"] == 0.0
    assert reward_of((-1.0, 0.0, 0.0), STRAIGHT, (2.0, 0.0, 0.0))[2]["progress_m"] == 0.0  # backwards: none


def shapely_box(x: float, y: float, yaw: float, length: float, width: float):
    """An oriented box as a shapely polygon, built from its corners independently of modules.metrics.boxes."""
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in
               ((length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2))]
    return shapely.Polygon(corners)


NUPLAN = RewardConfig(ego_length=5.18, ego_width=2.3, centre_offset=1.461)


@pytest.mark.parametrize("first, next_frame, agent, cfg, hit", [
    ((2.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.5, 0.0, 0.0, 0), LYFT, True),  # a car just ahead
    ((2.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 1.85, 0.0, 0), LYFT, True),  # beside: 1.85 < 0.925 + 0.95
    ((2.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 1.9, 0.0, 0), LYFT, False),  # 1.9 > 1.875: clear
    ((2.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 1.2, 0.0, 1), LYFT, True),  # a pedestrian (0.6 m): 1.2 < 1.225
    ((2.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 1.3, 0.0, 1), LYFT, False),  # and at 1.3: clear
    ((2.0, 1.0, 0.0), (2.0, 0.0, math.pi / 2), (1.0, 0.0, 0.0, 0), LYFT, True),  # a turned next frame: (2, 1) in s
    ((2.0, 1.0, 0.0), (2.0, 0.0, math.pi / 2), (1.0, -3.5, 0.0, 0), LYFT, False),  # (5.5, 1) across x: 4.55 > 4.435
    ((2.0, 0.0, 0.0), (2.0, 0.0, 0.0), (3.2, 0.0, math.pi / 2, 2), NUPLAN, True),  # the box centre 1.461 m ahead
    ((2.0, 0.0, 0.4), (2.0, 0.0, 0.0), (2.6, 2.1, 0.0, 0), LYFT, True),  # the yawed ego's front corner reaches it
])
def test_a_collision_with_a_logged_agent_is_penalised_and_terminal(first, next_frame, agent, cfg, hit):
    reward, collided, terms = reward_of(first, STRAIGHT, next_frame, [agent], cfg)
    # independently, in the state's frame: the agent box moved out of the next frame, the ego's at its pose
    fx, fy, fyaw = next_frame
    ax, ay, ayaw, category = agent
    world = (fx + math.cos(fyaw) * ax - math.sin(fyaw) * ay, fy + math.sin(fyaw) * ax + math.cos(fyaw) * ay)
    x, y, yaw = first
    ego = shapely_box(x + cfg.centre_offset * math.cos(yaw), y + cfg.centre_offset * math.sin(yaw), yaw,
                      cfg.ego_length, cfg.ego_width)
    assert ego.intersects(shapely_box(*world, ayaw + fyaw, *cfg.agent_sizes[category])) == hit
    assert collided == hit
    assert reward == pytest.approx(terms["progress_m"] - 10.0 * hit - 2.0 * terms["offroute"])
    no_offset = RewardConfig(ego_length=cfg.ego_length, ego_width=cfg.ego_width)
    if cfg is NUPLAN:  # without the offset the box would stop short of the cyclist
        assert not reward_of(first, STRAIGHT, next_frame, [agent], no_offset)[1]


# --- the transitions of a real sample ------------------------------------------------------------------------------
def test_the_transitions_of_a_sample_are_the_logs_steps(shards):
    """A two-frame window one plan step apart: the action is the logged future from s in s's frame, s' is the ego
    one step on (the origin of its own frame), the logged step is rewarded its distance, no collision."""
    module = tiny_module()
    features = compose_config("train", []).features
    fc = input_spec(features, dict(module.hparams["inputs"]), frames_per_future_step(features))
    assert fc.causal_interval == fc.future_stride == 2
    scene = load_scenes(shards / "lyft" / "train", 20, 13, 0, None, 1)[0].arrays
    t = 40
    batch = default_collate([build_sample(scene, t, fc, 0.0, np.random.default_rng(0), per_position=True)])
    tr = transitions(batch, module.reward)
    s = t - 2
    c, sn = math.cos(scene.ego_yaw[s]), math.sin(scene.ego_yaw[s])
    future = scene.ego_xy[s + 2 * np.arange(1, 16)] - scene.ego_xy[s]
    local = np.column_stack([c * future[:, 0] + sn * future[:, 1], -sn * future[:, 0] + c * future[:, 1]])
    np.testing.assert_allclose(tr.action[0, :, :2].numpy(), local, atol=1e-4)
    assert bool(tr.valid[0]) and float(tr.done[0]) == 0.0
    step = np.linalg.norm(scene.ego_xy[t] - scene.ego_xy[s])
    assert float(tr.terms["progress_m"][0]) == pytest.approx(step, abs=1e-4) and step > 0.5
    assert float(tr.reward[0]) == pytest.approx(step, abs=1e-4)
    for frame in (tr.state, tr.next_state):  # ego_mode full in its own frame: at the origin, along x
        np.testing.assert_allclose(frame["ego"][0, :4].numpy(), [0.0, 0.0, 1.0, 0.0], atol=1e-5)
    speed = np.linalg.norm(scene.ego_kinematics[t, 0:2])
    assert float(tr.next_state["ego"][0, 4]) == pytest.approx(speed, rel=1e-4)


def test_a_batch_without_transitions_is_a_one_line_error():
    module = tiny_module()
    batch = random_batch(module.model.inputs, 2)  # no per-frame targets
    with pytest.raises(InputError, match="per-frame targets"):
        transitions(batch, module.reward)
    def build(*overrides: str) -> TD3BCModule:  # the constructor itself (Hydra would wrap its error)
        cfg = OmegaConf.to_container(compose_config("train", [*TINY_BASELINES["td3_bc"], *overrides]).model,
                                     resolve=True)
        return TD3BCModule(**{k: v for k, v in cfg.items() if k != "_target_"})

    with pytest.raises(InputError, match="causal_len must be 2"):
        build("model.inputs.causal_len=1")
    with pytest.raises(InputError, match="model.reward: .*unexpected keyword"):
        build("+model.reward.bonus=1")
    with pytest.raises(InputError, match="model.td3: .*unexpected keyword"):
        build("+model.td3.gamma=0.9")


# --- the state normalisation ---------------------------------------------------------------------------------------
def test_the_state_normalisation_uses_the_valid_entries_and_leaves_padding_and_constants():
    module = tiny_module()
    batch = random_batch(module.model.inputs, 4, torch.Generator().manual_seed(3), per_position=True)
    batch["frame_mask"][0, 0] = False
    batch["ego"][..., 6] = 1.0  # a constant flag
    normaliser = StateNormaliser(module.model.inputs)
    halves = [{k: v[i:i + 2] for k, v in batch.items()} for i in (0, 2)]
    stats = [StateNormaliser.statistics(h) for h in halves]
    normaliser.fit({k: stats[0][k] + stats[1][k] for k in stats[0]})
    b = {k: v.numpy() for k, v in batch.items()}
    frame = b["frame_mask"]
    valid = {"ego": np.broadcast_to(frame, frame.shape),
             "agents": b["agents_mask"][..., None] & (b["agents"][..., 6] > 0) & frame[..., None, None],
             "lanes": b["lanes_mask"][..., None] & b["lanes_point_mask"] & frame[..., None, None],
             "crosswalks": b["crosswalks_mask"][..., None] & b["crosswalks_point_mask"] & frame[..., None, None]}
    for name, mask in valid.items():
        x = b[name][mask].astype(np.float64)
        mean, std = x.mean(0), x.std(0)
        constant = std < 1e-4
        np.testing.assert_allclose(getattr(normaliser, f"{name}_mean").numpy(), np.where(constant, 0, mean),
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(getattr(normaliser, f"{name}_std").numpy(), np.where(constant, 1, std), rtol=1e-5)
    assert normaliser.ego_std[6] == 1.0 and normaliser.ego_mean[6] == 0.0  # the constant flag passes unchanged
    one = {k: batch[k][:, 1] for k in SCENE_KEYS}
    out = normaliser(one)
    entries = valid["agents"][:, 1]
    agents = out["agents"].numpy()
    expected = (b["agents"][:, 1] - normaliser.agents_mean.numpy()) / normaliser.agents_std.numpy()
    np.testing.assert_allclose(agents[entries], expected[entries], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(agents[~entries], b["agents"][:, 1][~entries])  # padding and unseen as they were
    assert bool(normaliser.fitted)


# --- end to end ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_td3_bc_trains_and_its_checkpoint_holds_the_targets_and_the_state_statistics(td3_checkpoints, dataset):
    module = checks.check_trained(td3_checkpoints[dataset], "td3_bc", TD3BCModule)
    state = read_checkpoint(td3_checkpoints[dataset])["state_dict"]
    assert bool(state["model.normaliser.fitted"]) and any(k.startswith("target_critic.") for k in state)
    assert not torch.equal(module.model.normaliser.agents_std, torch.ones_like(module.model.normaliser.agents_std))
    assert int(state["critic_updates"]) == checks.STEPS
    assert module.hparams["footprint"]["length"] == {"lyft": 4.87, "nuplan": 5.176}[dataset]


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_td3_bc_evaluates_closed_and_open_loop_by_its_checkpoint(td3_checkpoints, cfg_eval, tmp_path, dataset):
    checks.check_evaluates(td3_checkpoints[dataset], cfg_eval, tmp_path, dataset, "td3_bc")


def test_the_bev_renders_a_td3_bc_checkpoint(td3_checkpoints, shards, tmp_path):
    checks.check_renders(td3_checkpoints["lyft"], shards, tmp_path)


def test_paper_size_has_table_1s_parameter_count(capsys):
    count = checks.check_paper_size("baseline/td3_bc", 2.8e6, capsys)
    module = instantiate(compose_config("train", ["experiment=baseline/td3_bc"]).model, _convert_="all")
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    assert trainable == count  # the target copies are not trainable and not counted


def test_size_sample_cpu_sizes_the_baseline(tmp_path):
    cfg, datamodule = checks.sample_cpu_config("td3_bc", tmp_path)
    assert cfg.model.critic.hidden_dim == 128 and cfg.model.optim.lr == 1.0e-3
    assert datamodule.per_position and datamodule.ego_perturbation is None and datamodule.perturb_std == 0.0
    assert datamodule.input_spec.frame == "ego" and datamodule.input_spec.ego_mode == "full"
    assert cfg.trainer.gradient_clip_val is None


def test_fit_start_refuses_ddp_without_unused_parameters_and_keeps_restored_statistics():
    """A DDP run must let DDP find the parameters a backward pass leaves out (the actor's in the critics' pass); a
    module whose statistics are restored (a resumed run) does not estimate them again."""
    module = tiny_module()
    module._trainer = SimpleNamespace(strategy=DDPStrategy(find_unused_parameters=False), datamodule=None)
    with pytest.raises(InputError, match="find_unused_parameters=true"):
        module.on_fit_start()
    module._trainer = SimpleNamespace(strategy=SingleDeviceStrategy("cpu"), datamodule=None)
    with pytest.raises(InputError, match="fit it with a datamodule"):
        module.on_fit_start()  # not fitted yet: it would read the training batches
    module.model.normaliser.fitted.fill_(True)
    module.on_fit_start()  # restored: nothing to read


# --- perturbed transitions (issue 23 item 2) -----------------------------------------------------------------------
def sample_batch(shards, frames=(40, 60, 80, 100, 120, 140, 160, 180)) -> tuple[dict, object, list[int]]:
    """Real two-frame windows of a Lyft training scene (their newest frames ``frames``), collated."""
    module = tiny_module()
    features = compose_config("train", []).features
    fc = input_spec(features, dict(module.hparams["inputs"]), frames_per_future_step(features))
    scene = load_scenes(shards / "lyft" / "train", 20, 13, 0, None, 1)[0].arrays
    frames = [t for t in frames if t + 2 * 15 < scene.num_frames]
    batch = default_collate([build_sample(scene, t, fc, 0.0, np.random.default_rng(0), per_position=True)
                             for t in frames])
    return batch, scene, frames


def world_pose(scene, frame: int, local) -> np.ndarray:
    """A pose (x, y, yaw) in the logged ego's frame at ``frame`` -> world."""
    c, s = math.cos(scene.ego_yaw[frame]), math.sin(scene.ego_yaw[frame])
    x, y, yaw = (float(v) for v in local)
    return np.array([scene.ego_xy[frame, 0] + c * x - s * y, scene.ego_xy[frame, 1] + s * x + c * y,
                     scene.ego_yaw[frame] + yaw])


def test_perturbed_transitions_score_off_route_first_steps_against_the_logged_path(shards):
    """Every row perturbed, every row's action moved sideways (noise std 4 m): each row's first step, taken to the
    world through its state's frame, is off-route exactly where its distance to the logged path (shapely, on the
    world log: the ego at s, its logged future, and the straight run behind s) exceeds 2 m, and its reward is the
    progress less the penalties; some rows fire and some do not. s is frame 0 moved (not the log's), s' frame 1."""
    batch, scene, frames = sample_batch(shards, frames=tuple(range(40, 200, 10)))
    module = tiny_module()
    tcfg = TransitionConfig.from_config({"perturbed_fraction": 1.0, "noisy_fraction": 1.0, "noise_lateral_std_m": 4.0})
    fired, margins = [], []
    for seed in range(5):  # 5 draws of every row: some first steps land within centimetres of the 2 m line
        tr = transitions(batch, module.reward, tcfg, torch.Generator().manual_seed(seed))
        assert bool(tr.valid.all()) and bool((tr.kind == NOISY).all())
        for row, t in enumerate(frames):
            s = t - 2
            frame = world_pose(scene, s, tr.origin[row].numpy())  # the perturbed ego's frame in the world
            c, sn = math.cos(frame[2]), math.sin(frame[2])
            ax, ay = (float(v) for v in tr.action[row, 0, :2])
            first = np.array([frame[0] + c * ax - sn * ay, frame[1] + sn * ax + c * ay])
            log = scene.ego_xy[[s, *(s + 2 * np.arange(1, 16))]]
            behind = scene.ego_xy[s] - 200.0 * np.array([math.cos(scene.ego_yaw[s]), math.sin(scene.ego_yaw[s])])
            distance = shapely.LineString(np.vstack([behind, log])).distance(shapely.Point(first))
            if abs(distance - 2.0) < 1e-3:
                continue
            assert float(tr.terms["offroute"][row]) == float(distance > 2.0), (seed, row, distance)
            collided = float(tr.terms["collision"][row])
            expected = float(tr.terms["progress_m"][row]) - 2.0 * (distance > 2.0) - 10.0 * collided
            assert float(tr.reward[row]) == pytest.approx(expected, abs=1e-5)
            fired.append(distance > 2.0)
            margins.append(abs(distance - 2.0))
            # s is frame 0 seen from the moved ego: not the logged frame's features
            assert not torch.equal(tr.state["lanes"][row], batch["lanes"][row, 0])
    assert any(fired) and not all(fired), fired
    assert min(margins) < 0.2  # the indicator is checked close to its threshold


def test_a_perturbed_state_is_its_scene_seen_from_the_moved_ego(shards):
    """``reframe`` of frame 0 by a perturbed row's origin equals the feature builder's frame at that pose (the
    scene's lanes, crosswalks and agents in the moved ego's frame), on the entities both select."""
    from pipelines.features import frame_features

    batch, scene, frames = sample_batch(shards, frames=(60,))
    module = tiny_module()
    features = compose_config("train", []).features
    fc = input_spec(features, dict(module.hparams["inputs"]), frames_per_future_step(features))
    tcfg = TransitionConfig.from_config({"perturbed_fraction": 1.0})
    tr = transitions(batch, module.reward, tcfg, torch.Generator().manual_seed(0))
    assert int(tr.kind[0]) == PERTURBED
    s = frames[0] - 2
    pose = world_pose(scene, s, tr.origin[0].numpy())
    expected = frame_features(scene, np.array([s]), pose[None, :2], np.array([pose[2]]), fc)
    for key, width in (("lanes", 6), ("crosswalks", 4)):  # selected by distance from the origin: matched by content
        ours = tr.state[key][0][batch[f"{key}_mask"][0, 0]][..., :width].numpy()
        theirs = expected[key][0][expected[f"{key}_mask"][0]][..., :width]
        if key == "lanes":
            assert len(ours) >= 3
        if len(ours) and len(theirs):
            gap = np.abs(ours[:, None] - theirs[None]).reshape(len(ours), len(theirs), -1).max(axis=-1).min(axis=1)
            assert (gap < 2e-3).mean() >= 0.8, gap
    # agents are selected by their distance from the (unmoved) logged ego: the same slots
    agents = batch["agents_mask"][0, 0].numpy()
    assert agents.any() and np.array_equal(agents, expected["agents_mask"][0])
    seen = expected["agents"][0][..., 6] > 0
    np.testing.assert_allclose(tr.state["agents"][0].numpy()[seen], expected["agents"][0][seen], atol=2e-3)
    np.testing.assert_allclose(tr.state["ego"][0].numpy()[:4], [0.0, 0.0, 1.0, 0.0], atol=1e-6)


def test_the_perturbed_fraction_and_the_noisy_fraction_are_respected(shards):
    batch, _, frames = sample_batch(shards)
    module = tiny_module()
    n = len(frames)
    for fraction, noisy in ((0.5, 0.5), (0.25, 0.0), (1.0, 1.0)):
        tcfg = TransitionConfig.from_config({"perturbed_fraction": fraction, "noisy_fraction": noisy})
        tr = transitions(batch, module.reward, tcfg, torch.Generator().manual_seed(1))
        perturbed = int((tr.kind != LOGGED).sum())
        assert perturbed == round(fraction * n)
        assert int((tr.kind == NOISY).sum()) == round(noisy * perturbed)
        logged = tr.kind == LOGGED  # the other rows are the log's
        assert torch.equal(tr.action[logged], batch["frame_target"][:, 0][logged])
        assert torch.equal(tr.demonstrated, tr.valid & (tr.kind != NOISY))
    with pytest.raises(InputError, match="perturbed_fraction must be from 0 to 1"):
        TransitionConfig.from_config({"perturbed_fraction": 1.5})
    with pytest.raises(InputError, match="model.transitions: .*unexpected keyword"):
        TransitionConfig.from_config({"fraction": 0.5})


def test_fraction_0_gives_the_logged_transitions_bit_for_bit(shards):
    """perturbed_fraction 0 (the old behaviour, one override away): s, s' are the window's frames, the action
    frame 0's logged future, the reward ``action_reward`` of it, exactly; nothing random is drawn."""
    batch, _, _ = sample_batch(shards)
    module = tiny_module("model.transitions.perturbed_fraction=0")
    assert module.transition_cfg.perturbed_fraction == 0.0
    generator = torch.Generator().manual_seed(5)
    state_before = generator.get_state()
    tr = transitions(batch, module.reward, module.transition_cfg, generator)
    assert torch.equal(generator.get_state(), state_before) and tr.kind is None
    for key in SCENE_KEYS:
        assert torch.equal(tr.state[key], batch[key][:, 0]) and torch.equal(tr.next_state[key], batch[key][:, 1])
    action = batch["frame_target"][:, 0]
    assert torch.equal(tr.action, action)
    reward, collided, terms = action_reward(action, batch["frame_ego_state0"][:, 0, :2], action[..., :2],
                                            action[:, 0], batch["agents"][:, 1], batch["agents_mask"][:, 1],
                                            module.reward)
    assert torch.equal(tr.reward, reward) and torch.equal(tr.done, collided.float())
    for name, value in terms.items():
        assert torch.equal(tr.terms[name], value)
    assert torch.equal(tr.valid, batch["frame_mask"][:, 0] & batch["frame_target_mask"][:, 0].all(dim=1))


def test_without_the_ego_velocity_the_actor_plans_the_same_for_any_velocity_and_the_critics_still_see_it():
    blind, seeing = tiny_module(), tiny_module("model.actor_ego_velocity=true")
    seeing.load_state_dict(blind.state_dict())
    for module in (blind, seeing):
        module.eval()
    batch = full_batch(blind, 4, seed=3)
    faster = {**batch, "ego": batch["ego"].clone()}
    faster["ego"][..., 4:6] = 3.0 * batch["ego"][..., 4:6] + 1.0  # vx, vy of ego_mode full
    with torch.no_grad():
        assert torch.equal(blind(batch).trajectories, blind(faster).trajectories)
        assert not torch.allclose(seeing(batch).trajectories, seeing(faster).trajectories)
        state = {key: batch[key][:, 0] for key in SCENE_KEYS}
        moved = {key: faster[key][:, 0] for key in SCENE_KEYS}
        action = torch.zeros(4, blind.model.inputs.future_steps, 3)
        q_slow = blind.model.critic.values(blind.model.critic.embed(state), action)[0]
        q_fast = blind.model.critic.values(blind.model.critic.embed(moved), action)[0]
    assert not torch.allclose(q_slow, q_fast)
