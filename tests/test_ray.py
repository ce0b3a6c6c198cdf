"""Collection over Ray with TorchRL's RayCollector, the project's env factory and policy (a local Ray instance)."""

import pytest
import ray  # in the test extra (pip install -e '.[test]'): a missing install fails here, it is not skipped
import torch
from torchrl.data import Bounded

from rlaif.agents import PolicyEnvConfig, PolicyEnvFactory, make_agent
from rlaif.reward import RewardModel, RewardModelConfig, load_reward_model, save_reward_model


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             object_store_memory=200 * 1024 ** 2)
    yield
    ray.shutdown()


def test_ray_collector_collects_with_the_reward_transform_over_two_workers(local_ray, tmp_path):
    from torchrl.collectors.distributed import RayCollector

    torch.manual_seed(0)
    rm = save_reward_model(tmp_path / "rm", RewardModel(RewardModelConfig(channels=4, hidden=8, ensemble_size=2)),
                           frames={"image_size": 32, "camera": "corner2", "frame_stride": 5})
    config = PolicyEnvConfig("reach", reward="reward_model", reward_path=str(rm), image_size=32, action_repeat=2,
                             frame_stack=None)
    agent = make_agent("sac", Bounded(-1.0, 1.0, (4,)), torch.device("cpu"), hidden_dim=16)
    collector = RayCollector([PolicyEnvFactory(config, seed=s) for s in range(2)], agent.policy,
                             frames_per_batch=40, total_frames=160, sync=True,
                             remote_configs={"num_cpus": 1, "num_gpus": 0, "memory": 512 * 1024 ** 2})
    batches = []
    try:
        for batch in collector:
            batches.append(batch)
    finally:
        collector.shutdown()
    frames = sum(b.numel() for b in batches)
    assert frames == 160 and all(b.numel() == 40 for b in batches)
    b = torch.cat([x.reshape(-1) for x in batches])
    assert b["pixels"].shape[-3:] == (3, 32, 32) and b["pixels"].dtype == torch.uint8
    assert b["observation"].shape[-1] == 39 and b["action"].shape[-1] == 4
    reward, env_reward = b["next", "reward"], b["next", "env_reward"]
    assert reward.shape == env_reward.shape == (frames, 1)
    assert (reward.abs() <= 1).all() and not torch.allclose(reward, env_reward)  # the model's tanh reward, not the env's
    # exactly what the saved model predicts on the collected frames
    with torch.no_grad():
        expected = load_reward_model(rm).eval().predict(b["next", "pixels"]).reshape(-1, 1)
    assert torch.allclose(reward, expected, atol=1e-5)
