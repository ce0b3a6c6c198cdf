import pytest
import torch
from tensordict import TensorDict

from rlaif.collect import GradedExpertPolicy
from rlaif.envs import make_metaworld_env


def _success(task, quality, seed):
    env = make_metaworld_env(task, from_pixels=False, seed=seed)
    td = env.rollout(500, GradedExpertPolicy(task, quality=quality, seed=seed))
    env.close()
    return bool(td["next", "success"].any())


def test_quality_knob_spans_success_to_failure():
    assert all(_success("button-press", 1.0, s) for s in range(3))
    assert not any(_success("push", 0.0, s) for s in range(3))


def test_policy_is_deterministic_for_a_seed_and_bounded():
    obs = torch.randn(7, 39)
    a = GradedExpertPolicy("push", quality=0.5, seed=3)
    b = GradedExpertPolicy("push", quality=0.5, seed=3)
    out_a = torch.stack([a(TensorDict({"observation": o}, []))["action"] for o in obs])
    out_b = torch.stack([b(TensorDict({"observation": o}, []))["action"] for o in obs])
    assert torch.equal(out_a, out_b)
    assert out_a.abs().max() <= 1.0 and out_a.dtype == torch.float32


def test_batched_and_init_reset():
    policy = GradedExpertPolicy("reach", quality=0.0, hold=5, seed=0)
    td = TensorDict({"observation": torch.zeros(2, 3, 39)}, [2, 3])
    out = policy(td).clone()
    assert out["action"].shape == (2, 3, 4)
    # quality 0: a held random action, identical within a block ...
    assert torch.equal(policy(td.clone())["action"], out["action"])
    # ... and is_init restarts the block schedule, drawing a new one
    td["is_init"] = torch.ones(2, 3, 1, dtype=torch.bool)
    assert not torch.equal(policy(td)["action"], out["action"])


def test_bad_quality():
    with pytest.raises(ValueError, match="quality"):
        GradedExpertPolicy("reach", quality=1.5)
