"""Policy snapshots: a SAC run's actor saved at each evaluation and played back by `rlaif collect --policy snapshots:DIR`."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rlaif.agents.sac import make_sac_actor
from rlaif.agents.snapshots import (
    SnapshotFactory, SnapshotPolicy, find_snapshots, load_policy_snapshot, pick_snapshot, read_snapshot_info,
    save_policy_snapshot,
)

RUN = {"task": "reach", "total_frames": 1000, "action_repeat": 2}


def _actor(seed=0, hidden=16, depth=2):
    torch.manual_seed(seed)
    return make_sac_actor(39, Bounded(-1.0, 1.0, (4,)), hidden=hidden, depth=depth)


def _obs(seed=0):
    return TensorDict({"observation": torch.randn(39, generator=torch.Generator().manual_seed(seed))}, [])


def test_a_snapshot_round_trips_the_actor_and_describes_itself(tmp_path):
    actor = _actor(hidden=16, depth=2)
    path = save_policy_snapshot(tmp_path / "policies", actor, frame=500, success_rate=0.4, meta=RUN)
    assert path.name == "frame_0000500.safetensors" and not list(tmp_path.rglob("*.tmp"))
    info = read_snapshot_info(path)
    assert (info.task, info.frame, info.total_frames, info.stage, info.success_rate) == ("reach", 500, 1000, 0.5, 0.4)
    assert (info.obs_dim, info.action_dim, info.hidden, info.depth, info.action_repeat) == (39, 4, 16, 2, 2)
    loaded = load_policy_snapshot(info)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(loaded(_obs())["action"], actor(_obs())["action"])
    with pytest.raises(ValueError, match="needs task"):
        save_policy_snapshot(tmp_path, actor, frame=0, success_rate=0.0, meta={"total_frames": 1, "action_repeat": 1})


def test_files_that_are_not_snapshots_are_refused_with_what_they_lack(tmp_path):
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "other.safetensors"), metadata={"task": "reach"})
    with pytest.raises(ValueError, match="not a policy snapshot.*lacks agent, frame"):
        read_snapshot_info(tmp_path / "other.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a tensor file")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        read_snapshot_info(tmp_path / "junk.safetensors")


def test_the_policy_holds_each_draw_for_the_action_repeat_and_replays_from_its_seed(tmp_path):
    actor = _actor()
    info = read_snapshot_info(save_policy_snapshot(tmp_path / "policies", actor, frame=0, success_rate=0.0, meta=RUN))
    policy = SnapshotPolicy(info, seed=3)
    actions = torch.stack([policy(_obs(t))["action"] for t in range(8)])
    assert torch.equal(actions[0::2], actions[1::2])  # action repeat 2: each draw held for two env steps
    assert not torch.equal(actions[0], actions[2]) and actions.abs().max() <= 1.0
    policy.reset(3)
    assert torch.equal(torch.stack([policy(_obs(t))["action"] for t in range(8)]), actions)
    policy.reset(4)
    assert not torch.equal(torch.stack([policy(_obs(t))["action"] for t in range(8)]), actions)
    mean = SnapshotPolicy(info, sample=False)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.allclose(mean(_obs())["action"], actor(_obs())["action"])


def test_its_draws_follow_the_actors_own_distribution(tmp_path):
    actor = _actor(seed=1)
    info = read_snapshot_info(save_policy_snapshot(tmp_path / "policies", actor, frame=0, success_rate=0.0,
                                                   meta={**RUN, "action_repeat": 1}))
    policy = SnapshotPolicy(info, seed=0)
    ours = torch.stack([policy(_obs())["action"] for _ in range(2000)])
    with set_exploration_type(ExplorationType.RANDOM):
        torchrl = actor(_obs().expand(20_000).clone())["action"]
    assert torch.allclose(ours.mean(0), torchrl.mean(0), atol=0.05)
    assert torch.allclose(ours.std(0), torchrl.std(0), atol=0.05)


def test_an_episode_gets_its_seeds_run_and_the_stage_nearest_its_quality(tmp_path):
    for run in ("a", "b"):
        for frame in (0, 400, 600, 1000):
            save_policy_snapshot(tmp_path / run / "policies", _actor(), frame=frame, success_rate=frame / 1000, meta=RUN)
    save_policy_snapshot(tmp_path / "c" / "policies", _actor(), frame=0, success_rate=0.0,
                         meta={**RUN, "task": "push"})
    found = find_snapshots(tmp_path)
    assert sorted(found) == ["push", "reach"] and len(found["reach"]) == 8
    pick = pick_snapshot(found["reach"], 0.45, seed=0)
    assert (pick.path.parent.parent.name, pick.frame) == ("a", 400)
    assert pick_snapshot(found["reach"], 0.5, seed=1).path.parent.parent.name == "b"
    assert pick_snapshot(found["reach"], 0.5, seed=0).frame == 400  # a tie goes to the earlier stage
    assert pick_snapshot(found["reach"], 1.0, seed=0).frame == 1000
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        pick_snapshot(found["reach"], 1.5, seed=0)
    factory = SnapshotFactory(tmp_path)
    assert factory.tasks == ("push", "reach")
    assert factory("reach", 0.0, 1).info.frame == 0
    with pytest.raises(ValueError, match="no snapshots of door-close"):
        factory("door-close", 0.0, 0)
    with pytest.raises(ValueError, match="no policies/frame_"):
        SnapshotFactory(tmp_path / "c" / "policies")
    with pytest.raises(ValueError, match="no such directory"):
        SnapshotFactory(tmp_path / "missing")


def test_a_run_saves_its_stages_and_collect_plays_them_beside_the_experts(tmp_path):
    """train-policy --policy-snapshots -> collect --policy snapshots:DIR from --first-index into a graded store."""
    from rlaif.collect import TrajectoryStore
    from rlaif_recipes.collect import CollectConfig, run as collect
    from rlaif_recipes.train_policy import TrainPolicyConfig, run as train

    runs = tmp_path / "runs"
    train(TrainPolicyConfig(out=str(runs / "reach"), task="reach", agent="sac", reward="env", frames=240,
                            seed_frames=120, eval_every=120, eval_episodes=1, hidden_dim=16, batch_size=8,
                            action_repeat=4, frames_per_batch=30, progress=False, eval_video=False,
                            policy_snapshots=True))
    infos = find_snapshots(runs)["reach"]
    assert [i.frame for i in infos] == [0, 120, 240] and {i.action_repeat for i in infos} == {4}
    store = tmp_path / "collect"
    common = dict(out=str(store), tasks=("reach",), episodes_per_task=2, qualities=(0.0, 1.0), image_size=32,
                  frame_stride=50, max_videos=0, progress=False)
    collect(CollectConfig(**common))
    collect(CollectConfig(**common, policy=f"snapshots:{runs}", first_index=2))
    metas = [TrajectoryStore(store / "store").meta(f"reach__{i:05d}") for i in range(4)]
    assert [m.policy for m in metas] == ["graded"] * 2 + [f"snapshots:{runs}"] * 2
    assert [m.quality for m in metas] == [0.0, 1.0, 0.0, 1.0]
    actions = TrajectoryStore(store / "store").load("reach__00002")["steps", "action"]
    assert all(torch.equal(actions[0::4], actions[k::4]) for k in (1, 2, 3))  # the agent's action repeat
    # a task the snapshots do not cover is refused before any episode, as is a pixel agent's snapshot
    with pytest.raises(ValueError, match="no snapshots of push"):
        CollectConfig(out=str(tmp_path / "x"), tasks=("reach", "push"), policy=f"snapshots:{runs}")
    with pytest.raises(ValueError, match="--agent sac"):
        TrainPolicyConfig(out=str(tmp_path / "y"), agent="drqv2", reward="env", policy_snapshots=True)
