"""DrQ-v2 components: augmentation, schedule, networks, loss targets / values, gradient routing, soft update."""

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from rlaif.agents import (Actor, Critic, DrQV2Loss, DrQV2Policy, Encoder, LinearSchedule, RandomShiftsAug,
                          clipped_noise_action)


# ------------------------------------------------------------- schedule
def test_linear_schedule():
    s = LinearSchedule(1.0, 0.1, 100)
    assert s(0) == 1.0 and s(100) == 0.1 and s(10_000) == 0.1 and s(-5) == 1.0
    assert math.isclose(s(50), 0.55) and math.isclose(s(25), 0.775)
    with pytest.raises(ValueError, match="duration"):
        LinearSchedule(1.0, 0.1, 0)


# --------------------------------------------------------- augmentation
def test_random_shift_is_an_integer_translation_with_replicate_padding():
    x = torch.arange(2 * 1 * 12 * 12, dtype=torch.float32).reshape(2, 1, 12, 12)
    shift = torch.tensor([[[[0, 0]]], [[[8, 3]]]])  # (N, 1, 1, 2): (x, y) in [0, 2 pad]
    padded = torch.nn.functional.pad(x, (4, 4, 4, 4), mode="replicate")
    for mode in ("crop", "bilinear"):
        aug = RandomShiftsAug(pad=4, mode=mode)
        y = aug(x, shift)
        # a shift of (sx, sy) crops padded[:, :, sy:sy+H, sx:sx+W], exactly (bilinear at integer offsets)
        torch.testing.assert_close(y[0], padded[0, :, 0:12, 0:12], atol=1e-3, rtol=0)
        torch.testing.assert_close(y[1], padded[1, :, 3:15, 8:20], atol=1e-3, rtol=0)
        z = aug(torch.randint(0, 255, (16, 9, 20, 20), dtype=torch.uint8))
        assert z.shape == (16, 9, 20, 20)
        with pytest.raises(ValueError, match="square"):
            aug(torch.zeros(1, 3, 8, 10))


def test_crop_mode_equals_the_original_bilinear_grid_sample():
    torch.manual_seed(0)
    x = torch.randint(0, 256, (32, 9, 84, 84), dtype=torch.uint8)
    shift = torch.randint(0, 9, (32, 1, 1, 2))
    crop = RandomShiftsAug(4, mode="crop")(x, shift)
    bilinear = RandomShiftsAug(4, mode="bilinear")(x, shift)
    assert crop.dtype == torch.uint8 and bilinear.dtype == torch.float32
    assert float((crop.float() - bilinear).abs().max()) < 1e-2  # grid rounding of the original, on 0-255
    with pytest.raises(ValueError, match="mode"):
        RandomShiftsAug(4, mode="nearest")


def test_random_shift_draws_all_offsets():
    torch.manual_seed(0)
    aug = RandomShiftsAug(pad=2)
    x = torch.zeros(400, 1, 8, 8)
    x[:, :, 4, 4] = 1.0  # a single bright pixel: its position after the shift reveals the offset
    y = aug(x)
    pos = y.flatten(1).argmax(1)
    rows, cols = pos // 8, pos % 8
    assert set(rows.tolist()) == set(range(2, 7)) and set(cols.tolist()) == set(range(2, 7))


# ------------------------------------------------------------- networks
def test_networks_match_drqv2_architecture():
    enc = Encoder(9)
    convs = [m for m in enc.modules() if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == \
        [(9, 32, (3, 3), (2, 2))] + [(32, 32, (3, 3), (1, 1))] * 3
    assert Encoder.out_dim(84) == 32 * 35 * 35  # DrQ-v2's repr_dim at 84x84
    h = enc(torch.full((2, 9, 84, 84), 255, dtype=torch.uint8))
    assert h.shape == (2, 32 * 35 * 35)
    # input normalisation x / 255 - 0.5 (folded into the first conv): the plain computation agrees
    frames = torch.randint(0, 256, (2, 9, 84, 84), dtype=torch.uint8)
    torch.testing.assert_close(enc(frames), enc.convnet(frames.float() / 255.0 - 0.5).flatten(1), atol=1e-5, rtol=1e-4)
    frames_f = frames.float().requires_grad_(False)
    g1 = torch.autograd.grad(enc(frames_f).sum(), enc.convnet[0].weight)[0]
    g2 = torch.autograd.grad(enc.convnet(frames_f / 255.0 - 0.5).flatten(1).sum(), enc.convnet[0].weight)[0]
    torch.testing.assert_close(g1, g2, atol=1e-2, rtol=1e-3)
    # the NHWC encoder computes the same function and gradients
    nhwc = Encoder(9, channels_last=True)
    nhwc.load_state_dict(enc.state_dict())
    assert nhwc.convnet[2].weight.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(nhwc(frames), enc(frames), atol=1e-5, rtol=1e-4)
    g3 = torch.autograd.grad(nhwc(frames_f).sum(), nhwc.convnet[0].weight)[0]
    torch.testing.assert_close(g3, g1, atol=1e-2, rtol=1e-3)
    actor, critic = Actor(100, 4), Critic(100, 4)
    assert isinstance(actor.trunk[1], nn.LayerNorm) and actor.trunk[0].out_features == 50
    assert isinstance(actor.trunk[2], nn.Tanh) and actor.policy[0].out_features == 1024
    assert critic.Q1[0].in_features == 54 and critic.Q2[2].out_features == 1024
    # orthogonal init: rows of a square orthogonal weight are orthonormal; biases start at zero
    w = critic.Q1[2].weight
    torch.testing.assert_close(w @ w.T, torch.eye(1024), atol=1e-4, rtol=0)
    assert float(critic.Q1[2].bias.detach().abs().max()) == 0.0
    mean = actor(torch.randn(5, 100) * 10)
    assert float(mean.abs().max()) <= 1.0


def test_clipped_noise_action():
    torch.manual_seed(0)
    mean = torch.zeros(10000, 4, requires_grad=True)
    a = clipped_noise_action(mean, 1.0, 0.3)
    assert float(a.abs().max()) <= 0.3 + 1e-6
    a.sum().backward()  # straight-through clamp: gradient 1 everywhere
    assert torch.equal(mean.grad, torch.ones_like(mean))
    b = clipped_noise_action(torch.full((1000, 4), 0.95), 1.0, None)
    assert float(b.max()) < 1.0 and float(b.max()) > 0.99  # clamped into (-1, 1)


def test_policy_is_deterministic_only_in_eval_mode():
    torch.manual_seed(0)
    enc = Encoder(9)
    actor = Actor(Encoder.out_dim(16), 4, hidden_dim=32)
    policy = DrQV2Policy(enc, actor, stddev=0.5)
    td = TensorDict({"pixels": torch.randint(0, 255, (3, 9, 16, 16), dtype=torch.uint8)}, [3])
    mean = actor(enc(td["pixels"]))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(policy(td.clone())["action"], mean.detach())
    noisy = policy(td.clone())["action"]
    assert not torch.allclose(noisy, mean)
    policy.stddev = 0.0
    assert policy.stddev == 0.0 and "_stddev" in dict(policy.named_buffers())
    torch.testing.assert_close(policy(td.clone())["action"], mean.detach())


# ------------------------------------------------------- loss, by hand
class LinearEncoder(nn.Module):
    """Flattens the (float) frames and scales them: h = w * x."""

    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.tensor(1.0))

    def forward(self, x):
        return self.w * x.float().flatten(1)


class SumActor(nn.Module):
    """mean = tanh(v * sum(h)) on every action dimension."""

    def __init__(self, action_dim=2):
        super().__init__()
        self.v = nn.Parameter(torch.tensor(0.5))
        self.action_dim = action_dim

    def forward(self, h):
        return torch.tanh(self.v * h.sum(-1, keepdim=True)).expand(-1, self.action_dim)


class TwinCritic(nn.Module):
    """Q1 = c1 * sum(h) + sum(a), Q2 = c2 * sum(h) - sum(a)."""

    def __init__(self):
        super().__init__()
        self.c1 = nn.Parameter(torch.tensor(1.0))
        self.c2 = nn.Parameter(torch.tensor(2.0))

    def forward(self, h, a):
        s, sa = h.sum(-1, keepdim=True), a.sum(-1, keepdim=True)
        return self.c1 * s + sa, self.c2 * s - sa


def hand_batch():
    # 2 samples, "frames" of 2 values each (the toy encoder flattens); rewards, discounts, actions chosen by hand
    return TensorDict({
        "pixels": torch.tensor([[[[1.0]], [[2.0]]], [[[0.5]], [[-1.0]]]]),  # (2, 2, 1, 1): sum(h) = 3, -0.5
        "action": torch.tensor([[0.1, 0.2], [-0.3, 0.0]]),
        "discount": torch.tensor([[0.9 ** 3], [0.0]]),
        ("next", "pixels"): torch.tensor([[[[0.2]], [[0.3]]], [[[1.0]], [[1.0]]]]),  # sum(h') = 0.5, 2
        ("next", "reward"): torch.tensor([[1.5], [-2.0]]),
    }, [2])


def test_loss_against_hand_computed_values():
    loss = DrQV2Loss(LinearEncoder(), SumActor(), TwinCritic(), stddev=0.0, augmentation=None)
    out = loss(hand_batch())
    # next: a' = tanh(0.5 * s') on both dims (std 0); Q1' = s' + 2 a', Q2' = 2 s' - 2 a'
    a0, a1 = math.tanh(0.25), math.tanh(1.0)
    q1n = [0.5 + 2 * a0, 2.0 + 2 * a1]
    q2n = [1.0 - 2 * a0, 4.0 - 2 * a1]
    y = [1.5 + 0.9 ** 3 * min(q1n[0], q2n[0]), -2.0 + 0.0 * min(q1n[1], q2n[1])]
    assert math.isclose(float(out["critic_target_q"]), (y[0] + y[1]) / 2, rel_tol=1e-5)
    # current: Q1 = s + sum(a), Q2 = 2 s - sum(a) with s = 3, -0.5 and sum(a) = 0.3, -0.3
    q1, q2 = [3.3, -0.8], [5.7, -0.7]
    lc = sum((q - t) ** 2 for q, t in zip(q1, y)) / 2 + sum((q - t) ** 2 for q, t in zip(q2, y)) / 2
    assert math.isclose(float(out["loss_critic"]), lc, rel_tol=1e-5)
    # actor: pi = tanh(0.5 s) on both dims; -min(s + 2 pi, 2 s - 2 pi), averaged
    pis = [math.tanh(1.5), math.tanh(-0.25)]
    la = -sum(min(s + 2 * p, 2 * s - 2 * p) for s, p in zip([3.0, -0.5], pis)) / 2
    assert math.isclose(float(out["loss_actor"]), la, rel_tol=1e-5)


def test_target_uses_target_critic_and_clipped_noise():
    critic = TwinCritic()
    loss = DrQV2Loss(LinearEncoder(), SumActor(), critic, stddev=1.0, stddev_clip=0.3, augmentation=None)
    updater = SoftUpdate(loss, tau=0.01)
    assert updater.initialized  # TorchRL copies online -> target at construction: target c1 = 1
    # move the online critic away: the target must not follow until the soft update
    with torch.no_grad():
        critic.c1.fill_(10.0)
    torch.manual_seed(0)
    batch = hand_batch()
    out = loss(batch)
    torch.manual_seed(0)
    eps = (torch.randn(2, 2) * 1.0).clamp(-0.3, 0.3)  # the first noise draw is the target action's
    s_next = torch.tensor([0.5, 2.0])
    a = (torch.tanh(0.5 * s_next).unsqueeze(1) + eps).clamp(-1 + 1e-6, 1 - 1e-6)
    q1n, q2n = 1.0 * s_next + a.sum(1), 2.0 * s_next - a.sum(1)  # target critic: c1 = 1 still
    y = batch["next", "reward"].squeeze(1) + batch["discount"].squeeze(1) * torch.minimum(q1n, q2n)
    assert math.isclose(float(out["critic_target_q"]), float(y.mean()), rel_tol=1e-5)
    updater.step()
    target_c1 = float(loss.target_critic_params["c1"])
    assert math.isclose(target_c1, 0.99 * 1.0 + 0.01 * 10.0, rel_tol=1e-6)


def test_encoder_learns_through_the_critic_only():
    enc, actor, critic = LinearEncoder(), SumActor(), TwinCritic()
    loss = DrQV2Loss(enc, actor, critic, stddev=0.2, augmentation=None)
    out = loss(hand_batch())
    out["loss_actor"].backward(retain_graph=True)
    assert enc.w.grad is None  # the actor sees detached features
    assert actor.v.grad is not None and float(actor.v.grad.abs()) > 0
    actor.v.grad = None
    critic.zero_grad()
    out["loss_critic"].backward()
    assert enc.w.grad is not None and float(enc.w.grad.abs()) > 0
    assert actor.v.grad is None  # a' is computed without gradient
    assert float(critic.c1.grad.abs()) > 0


def test_update_steps_critic_first_then_actor_with_the_updated_critic():
    torch.manual_seed(0)
    rd = Encoder.out_dim(16)
    enc, actor, critic = Encoder(9), Actor(rd, 4, hidden_dim=32), Critic(rd, 4, hidden_dim=32)
    loss = DrQV2Loss(enc, actor, critic)
    copt = torch.optim.Adam(list(enc.parameters()) + list(loss.critic_params.values(True, True)), lr=1e-3)
    aopt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    batch = TensorDict({"pixels": torch.randint(0, 255, (8, 9, 16, 16), dtype=torch.uint8),
                        "action": torch.rand(8, 4) * 2 - 1, "discount": torch.full((8, 1), 0.97),
                        ("next", "pixels"): torch.randint(0, 255, (8, 9, 16, 16), dtype=torch.uint8),
                        ("next", "reward"): torch.randn(8, 1)}, [8])
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    torch.manual_seed(1)
    out = loss.update(batch, copt, aopt)
    assert set(out.keys()) >= {"loss_critic", "loss_actor"}
    after = {k: v.clone() for k, v in loss.state_dict().items()}
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("encoder.") for k in changed)
    assert any(k.startswith("actor.") for k in changed)
    assert any(k.startswith("critic_params.") for k in changed)
    assert not any(k.startswith("target_critic_params.") for k in changed)  # only SoftUpdate moves the target
    got = [p.grad.clone() for p in actor.parameters()]

    def actor_grads(critic_state: dict) -> list[torch.Tensor]:
        """The actor's gradient at its pre-update weights, on the same features and noise, under a critic."""
        loss.load_state_dict(before)
        torch.manual_seed(1)
        _, h = loss.critic_loss(batch)  # the features (and random draws) of the update's critic step
        loss.load_state_dict({**before, **{k: v for k, v in critic_state.items() if k.startswith("critic_params.")}})
        for p in actor.parameters():
            p.grad = None
        loss.actor_loss(h).backward(inputs=list(actor.parameters()))
        return [p.grad.clone() for p in actor.parameters()]

    with_updated = actor_grads(after)
    with_old = actor_grads(before)
    # the actor step used the critic *after* its step: its gradient is the updated critic's, not the old one's
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(got, with_updated))
    assert not all(torch.allclose(a, b, atol=1e-6) for a, b in zip(got, with_old))