import math

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rlaif.envs import make_metaworld_env
from rlaif.reward import RewardModelTransform
from rlaif.reward.liv import LIVEncoder, LIVReward, TextEncoder, liv_loss, train_liv


def _episode(n, bright_end, success=True):
    px = torch.linspace(20, bright_end, n).round().to(torch.uint8)[:, None, None, None].expand(n, 3, 32, 32).clone()
    succ = torch.zeros(n, 1, dtype=torch.bool)
    succ[-1] = success
    return TensorDict({"pixels": px, "next": {"success": succ}}, [n])


def test_liv_value_term_matches_hand_computation():
    class Fixed(torch.nn.Module):  # embeddings chosen so that the similarities are known
        def forward(self, pixels):
            v = pixels.float().mean((-1, -2, -3)) / 255.0
            return torch.stack([v, (1 - v * v).clamp(min=0).sqrt()], -1)

    enc, text = Fixed(), TextEncoder(dim=2)
    full = torch.full((1, 3, 4, 4), 255, dtype=torch.uint8)
    zero = torch.zeros(1, 3, 4, 4, dtype=torch.uint8)
    batch = {"initial": zero, "current": zero, "next": full, "goal": full}
    loss = liv_loss(enc, text, batch, gamma=0.5, scale=1.0, texts=["reach a goal position"])
    # S(o0,g) = 0, S(o,g) = 0, S(o',g) = 1, r = -1: value = 0.5 * 0 + log(exp(-(-1 + 0.5 * 1 - 0))) = 0.5
    # InfoNCE with one sample is 0 (softmax over one logit)
    assert math.isclose(loss.item(), 0.5, rel_tol=1e-5)


def test_train_liv_ranks_goal_like_frames_higher_and_plugs_into_the_env():
    eps = [_episode(12, 230), _episode(12, 220), _episode(12, 240)]
    enc, text = train_liv(eps, ["push the puck to a goal"] * 3, steps=60, batch_size=8, seed=0)
    reward = LIVReward.from_goal_frames(enc, torch.stack([e["pixels"][-1] for e in eps]))
    r = reward.rewards(eps[0]["pixels"])
    assert r[-1] > r[0]  # the end of a successful episode is closer to the goal than its start
    text_reward = LIVReward.from_text(enc, text, "push the puck to a goal")
    assert text_reward.rewards(eps[0]["pixels"]).shape == (12,)
    env = TransformedEnv(make_metaworld_env("push", image_size=32, seed=0), RewardModelTransform(reward))
    check_env_specs(env)
    td = env.rollout(2)
    assert td["next", "reward"].abs().max() <= 1.0 + 1e-6


def test_encoders_are_normalised():
    e = LIVEncoder(dim=8)(torch.randint(0, 255, (2, 5, 3, 32, 32), dtype=torch.uint8))
    assert e.shape == (2, 5, 8) and torch.allclose(e.norm(dim=-1), torch.ones(2, 5), atol=1e-5)
    t = TextEncoder(dim=8)(["open a drawer", "open the drawer!"])
    assert torch.allclose(t.norm(dim=-1), torch.ones(2), atol=1e-5)
