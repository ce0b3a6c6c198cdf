"""PEBBLE's unsupervised pre-training: the k-NN state-entropy reward, the critic reset, and the loop's phase."""

import json
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from rlaif.agents.exploration import StateEntropyReward, knn_distance
from rlaif.agents.replay import FrameReplay
from rlaif.agents.sac import make_sac_agent


def test_knn_distance_is_the_kth_smallest_distance_whatever_the_chunking():
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(300, 5, generator=g)
    x = ref[:17]
    brute = torch.cdist(x, ref).sort(1).values[:, 4]  # the state itself is the first neighbour
    torch.testing.assert_close(knn_distance(x, ref, 5), brute)
    torch.testing.assert_close(knn_distance(x, ref, 5, chunk=7), brute)
    assert float(knn_distance(x, ref, 1).abs().max()) == 0.0  # k = 1 is the state itself
    with pytest.raises(ValueError, match="at least k reference states"):
        knn_distance(x, ref[:3], 5)


def test_state_entropy_reward_is_the_distance_over_the_running_std_and_restores():
    g = torch.Generator().manual_seed(1)
    ref = torch.randn(200, 3, generator=g)
    reward = StateEntropyReward(k=6)
    a, b = ref[:50], ref[50:120]
    reward(a, ref)
    out = reward(b, ref)
    seen = torch.cat([knn_distance(a, ref, 6), knn_distance(b, ref, 6)])
    assert reward.count == 120
    assert reward.std == pytest.approx(float(seen.std()), rel=1e-5)
    torch.testing.assert_close(out.squeeze(1), knn_distance(b, ref, 6) / float(seen.std()), rtol=1e-5, atol=1e-6)
    # isolated states earn more than crowded ones
    crowd = torch.cat([torch.zeros(50, 3) + 0.01 * torch.randn(50, 3, generator=g), torch.full((1, 3), 5.0)])
    r = StateEntropyReward()(crowd, crowd)
    assert float(r[-1]) > 10 * float(r[:-1].max())
    restored = StateEntropyReward(k=6)
    restored.load_state_dict(json.loads(json.dumps(reward.state_dict())))
    assert restored.std == reward.std and restored.count == reward.count
    with pytest.raises(ValueError, match="k = 5"):
        StateEntropyReward(k=5).load_state_dict(reward.state_dict())


def test_reset_critic_reinitialises_q_and_targets_only():
    torch.manual_seed(0)
    agent = make_sac_agent(39, Bounded(-1.0, 1.0, (4,)), hidden=32, depth=2)
    batch = TensorDict({"observation": torch.randn(8, 39), "action": torch.rand(8, 4) * 2 - 1,
                        "next": {"observation": torch.randn(8, 39), "reward": torch.randn(8, 1),
                                 "done": torch.zeros(8, 1, dtype=torch.bool),
                                 "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
    agent.update(batch)
    q_before = agent.loss.qvalue_network_params.clone()
    actor_before = agent.loss.actor_network_params.clone()
    assert agent.critic_optim.state
    agent.reset_critic(torch.Generator().manual_seed(3))
    q_after = agent.loss.qvalue_network_params
    for key, w in q_after.items(True, True):
        assert not torch.equal(w, q_before.get(key)), key
        torch.testing.assert_close(agent.loss.target_qvalue_network_params.get(key), w)
    for key, w in agent.loss.actor_network_params.items(True, True):
        assert torch.equal(w, actor_before.get(key)), key
    assert not agent.critic_optim.state
    reset = agent.loss.qvalue_network_params.get(("module", "0", "weight")).detach().clone()
    agent.update(batch)  # the optimiser still holds the very parameters the loss uses: they move
    assert not torch.equal(agent.loss.qvalue_network_params.get(("module", "0", "weight")), reset)


def test_replay_stored_returns_every_row_or_a_uniform_subset():
    rb = FrameReplay(64, streams=2, frame_key=None, obs_keys=("observation",), stack=1, n_step=1)
    for s in range(2):
        rows = TensorDict({"observation": torch.arange(10.0).view(-1, 1).expand(10, 3) + 100 * s,
                           "action": torch.zeros(10, 4), "reward": torch.zeros(10, 1),
                           "first": torch.zeros(10, 1, dtype=torch.bool), "terminated": torch.zeros(10, 1, dtype=torch.bool),
                           "truncated": torch.zeros(10, 1, dtype=torch.bool), "step": torch.zeros(10, 1, dtype=torch.int32)},
                          [10])
        rb.extend(rows, stream=s)
    every = rb.stored("observation")
    assert every.shape == (20, 3) and sorted(every[:, 0].tolist()) == sorted([*range(10), *range(100, 110)])
    some = rb.stored("observation", max_rows=5, generator=torch.Generator().manual_seed(0))
    assert some.shape == (5, 3) and len(set(some[:, 0].tolist())) == 5
    with pytest.raises(KeyError, match="not 'pixels'"):
        rb.stored("pixels")


def test_train_policy_with_unsupervised_pretraining_resets_the_critic_once(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "rlaif_recipes.cli", "train-policy", "--out", str(out), "--task", "reach", "--agent", "sac",
           "--reward", "env", "--frames", "600", "--seed-frames", "100", "--unsup-frames", "200",
           "--action-repeat", "2", "--eval-every", "600", "--hidden-dim", "32", "--batch-size", "16",
           "--eval-episodes", "1", "--frames-per-batch", "25", "--no-progress", "--no-eval-video"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = json.loads((out / "checkpoint" / "latest" / "state.json").read_text())
    assert ckpt["critic_reset"] is True
    # collector batches of 25 env steps; those ending at steps 50, 75, 100, 125 lie in [seed 50, seed + unsup 150):
    # 4 batches x 12 updates (one per 2 steps) x 16 states scored each
    assert ckpt["entropy"]["count"] == 4 * 12 * 16
    rows = list(open(out / "logs" / "train_policy" / "scalars" / "train" / "entropy_reward.csv"))
    frames = [int(float(r.split(",")[0])) for r in rows]
    assert frames and min(frames) >= 100 and max(frames) < 300  # logged only inside the phase (frames 100 to 300)


def test_unsupervised_pretraining_is_refused_for_drqv2_before_any_work(tmp_path):
    from rlaif_recipes.train_policy import TrainPolicyConfig

    with pytest.raises(ValueError, match="needs --agent sac"):
        TrainPolicyConfig(out=str(tmp_path / "a"), agent="drqv2", reward="env", unsup_frames=1000)
    assert not (tmp_path / "a").exists()
    config = TrainPolicyConfig(out=str(tmp_path / "b"), agent="sac", reward="preference", teacher="oracle",
                               seed_frames=1000, unsup_frames=3000)
    assert config.feedback_config().first_query == 4000 // config.action_repeat  # after both phases
