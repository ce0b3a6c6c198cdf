"""FrameReplay: frames stored once, stacks and n-step returns rebuilt at sample time, relabelling, checkpoints."""

import json
import math

import pytest
import torch
from tensordict import TensorDict

from rlaif.agents import FrameReplay, transitions_to_rows

GAMMA = 0.9


def frame_value(e: int, i: int) -> int:
    return (e * 37 + i * 3) % 251


def collector_batch(lengths, terminated, start_episode=0):
    """What a collector yields for consecutive episodes: step ``i`` of episode ``e`` moves frame (e, i) -> (e, i+1)."""
    rows = []
    for e, (length, term) in enumerate(zip(lengths, terminated), start=start_episode):
        for i in range(length):
            last = i == length - 1
            rows.append(TensorDict({
                "pixels": torch.full((3, 4, 4), frame_value(e, i), dtype=torch.uint8),
                "observation": torch.tensor([float(e), float(i)]),
                "step_count": torch.tensor([i]),
                "action": torch.tensor([float(e), float(i)]),
                "next": {
                    "pixels": torch.full((3, 4, 4), frame_value(e, i + 1), dtype=torch.uint8),
                    "observation": torch.tensor([float(e), float(i + 1)]),
                    "reward": torch.tensor([100.0 * e + i + 1]),
                    "env_reward": torch.tensor([0.5]),
                    "success": torch.tensor([False]),
                    "terminated": torch.tensor([last and term]),
                    "truncated": torch.tensor([last and not term]),
                    "done": torch.tensor([last]),
                },
            }, []))
    return torch.stack(rows)


def expected(e, i, length, term, n, reward=lambda e, j: 100.0 * e + j + 1):
    k = min(n, length - i)
    ret = sum(GAMMA ** t * reward(e, i + t) for t in range(k))
    terminated = term and i + k == length
    return k, ret, 0.0 if terminated else GAMMA ** k


def check_sample(batch, lengths, terminated, n, stack, reward=lambda e, j: 100.0 * e + j + 1):
    for b in range(batch.shape[0]):
        e, i = (int(x) for x in batch["observation"][b])
        length, term = lengths[e], terminated[e]
        k, ret, disc = expected(e, i, length, term, n, reward)
        assert batch["next", "observation"][b].tolist() == [e, i + k]
        assert batch["action"][b].tolist() == [e, i]
        assert math.isclose(float(batch["next", "reward"][b]), ret, rel_tol=1e-5)
        assert math.isclose(float(batch["discount"][b]), disc, rel_tol=1e-6, abs_tol=1e-7)
        assert bool(batch["next", "terminated"][b]) == (disc == 0.0)
        for prefix, j in (((), i), (("next",), i + k)):
            # the stack repeats the episode's first frame near its start, like CatFrames
            want = [frame_value(e, max(j - s, 0)) for s in range(stack - 1, -1, -1)]
            got = batch[(*prefix, "pixels")][b].reshape(stack, 3, 4, 4)[:, 0, 0, 0].tolist()
            assert got == want, (prefix, e, i, got, want)


def test_rows_store_each_frame_once():
    batch = collector_batch([3, 2], [False, True])
    rows = transitions_to_rows(batch)
    # 5 transitions + 2 episode-start rows; each frame exactly once
    assert rows.shape[0] == 7
    assert rows["first"].squeeze(-1).tolist() == [True, False, False, False, True, False, False]
    assert rows["pixels"][:, 0, 0, 0].tolist() == [frame_value(0, i) for i in range(4)] + [frame_value(1, i) for i in range(3)]
    assert rows["step"].squeeze(-1).tolist() == [0, 1, 2, 3, 0, 1, 2]
    assert rows["reward"].squeeze(-1).tolist() == [0, 1, 2, 3, 0, 101, 102]


@pytest.mark.parametrize("n,stack", [(3, 3), (1, 1), (5, 2)])
def test_nstep_and_frame_stack_at_sample_time(tmp_path, n, stack):
    lengths, term = [6, 2, 9, 1, 4], [False, True, True, False, False]
    rb = FrameReplay(1000, stack=stack, n_step=n, gamma=GAMMA, obs_keys=("observation",), scratch_dir=tmp_path)
    rb.extend_batch(collector_batch(lengths, term))
    batch = rb.sample(400, generator=torch.Generator().manual_seed(0))
    check_sample(batch, lengths, term, n, stack)
    # every source has a successor: episode-final frames are never sources; the 1-step episode is still usable
    assert {0, 1, 2, 3} <= set(int(x) for x in batch["observation"][:, 0])
    # sources need n stored rows ahead: the last episode (4 steps) only offers its steps i <= 4 - n
    last = batch["observation"][:, 0] == 4
    assert bool((batch["observation"][last, 1] <= 4 - n).all())


def test_a_sample_without_frames_is_the_sample_with_them_less_the_frames(tmp_path):
    lengths, term = [6, 2, 9, 1, 4], [False, True, True, False, False]
    rb = FrameReplay(1000, stack=3, n_step=2, gamma=GAMMA, obs_keys=("observation",), scratch_dir=tmp_path)
    rb.extend_batch(collector_batch(lengths, term))
    full = rb.sample(64, generator=torch.Generator().manual_seed(1))
    light = rb.sample(64, generator=torch.Generator().manual_seed(1), frames=False)
    assert "pixels" in full.keys() and ("next", "pixels") in full.keys(True)
    assert set(light.keys(True)) == set(full.keys(True)) - {"pixels", ("next", "pixels")}
    assert (light == full.exclude("pixels", ("next", "pixels"))).all()


def test_streams_wraparound_and_episode_cut_by_resume(tmp_path):
    # stream 1's last episode is cut (no done flag) and a new one starts: treated as truncation, bootstrap
    lengths, term = [7, 5, 8, 6, 9, 4], [True, False, True, False, True, False]
    b0 = collector_batch(lengths, term)
    cut = collector_batch([5], [False])[:3]  # episode 0 of stream 1, cut after 3 steps
    cut["next", "done"][:] = False
    cut["next", "truncated"][:] = False
    rest = collector_batch([6, 7], [True, False], start_episode=1)
    rb = FrameReplay(2 * 24, streams=2, stack=3, n_step=3, gamma=GAMMA, obs_keys=("observation",), scratch_dir=tmp_path)
    rb.extend(transitions_to_rows(b0), 0)  # 39 + 6 rows > 24: the stream wraps around
    rb.extend(transitions_to_rows(cut), 1)
    rb.extend(transitions_to_rows(rest), 1)
    assert rb.written == [45, 4 + 7 + 8]
    assert len(rb) == 24 + 19
    batch = rb.sample(600, generator=torch.Generator().manual_seed(1))
    obs = batch["observation"]
    s1 = batch["index"] >= (1 << 40)
    check_sample(batch[~s1], lengths, term, 3, 3)
    # stream 1: episode 0 has 3 stored steps and must bootstrap from its last frame
    check_sample(batch[s1], [3, 6, 7], [False, True, False], 3, 3)
    # only rows still in the ring (rows 21-44 of stream 0) with their 2-frame history are sources:
    # episodes 0-2 (rows 0-22) are gone, episode 3 starts at row 23
    assert int(obs[~s1][:, 0].min()) == 3
    assert bool((obs[s1][:, 0] == 0).any())


def test_relabel_rewards_changes_samples(tmp_path):
    lengths, term = [5, 6], [False, True]
    rb = FrameReplay(100, stack=3, n_step=3, gamma=GAMMA, obs_keys=("observation",), scratch_dir=tmp_path)
    rb.extend_batch(collector_batch(lengths, term))
    # a "reward model" of the frame a transition reaches: here a function of the frame's pixel value
    n = rb.relabel(lambda rows: rows["pixels"][:, 0, 0, 0].float().unsqueeze(-1) / 10.0)
    assert n == len(rb) == 13
    batch = rb.sample(200, generator=torch.Generator().manual_seed(2))
    check_sample(batch, lengths, term, 3, 3, reward=lambda e, j: frame_value(e, j + 1) / 10.0)


def test_dumps_loads_roundtrip(tmp_path):
    lengths, term = [5, 6], [False, True]
    rb = FrameReplay(100, stack=3, n_step=3, gamma=GAMMA, obs_keys=("observation",), scratch_dir=tmp_path / "a")
    rb.extend_batch(collector_batch(lengths, term))
    rb.dumps(tmp_path / "ckpt")
    rb2 = FrameReplay(100, stack=3, n_step=3, gamma=GAMMA, obs_keys=("observation",), scratch_dir=tmp_path / "b")
    rb2.loads(tmp_path / "ckpt")
    assert rb2.written == rb.written and len(rb2) == len(rb)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    a, b = rb.sample(64, generator=g()), rb2.sample(64, generator=g())
    assert (a == b).all()
    # writing after loading goes to the new scratch storage, not into the checkpoint
    rb2.extend_batch(collector_batch([4], [False], start_episode=2))
    rb3 = FrameReplay(100, stack=3, n_step=3, gamma=GAMMA, obs_keys=("observation",), scratch_dir=tmp_path / "c")
    rb3.loads(tmp_path / "ckpt")
    assert rb3.written == [13]
    with pytest.raises(ValueError, match="capacity"):
        FrameReplay(50, stack=3, n_step=3, scratch_dir=tmp_path / "d").loads(tmp_path / "ckpt")


def test_a_wrapped_ring_resumes_exactly_and_loads_without_pickle(tmp_path):
    """A dump of a ring that has wrapped keeps every row's position: writes after the load land where they
    would have, and samples equal the uninterrupted buffer's. The dump holds safetensors and JSON only."""
    make = lambda d: FrameReplay(24, stack=2, n_step=2, gamma=GAMMA, obs_keys=("observation",),  # noqa: E731
                                 scratch_dir=tmp_path / d)
    rb = make("a")
    rb.extend_batch(collector_batch([9, 8, 7], [False, True, False]))  # 27 rows: wrapped past capacity 24
    rb.dumps(tmp_path / "ckpt")
    assert {p.suffix for p in (tmp_path / "ckpt").iterdir()} == {".safetensors", ".json"}
    rb2 = make("b")
    rb2.loads(tmp_path / "ckpt")
    more = collector_batch([6], [False], start_episode=3)
    rb.extend_batch(more)
    rb2.extend_batch(more)
    assert rb2.written == rb.written == [34]
    g = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    assert (rb.sample(64, generator=g()) == rb2.sample(64, generator=g())).all()
    rows = lambda r: r.buffers[0].storage.get(torch.arange(24))  # noqa: E731
    assert (rows(rb) == rows(rb2)).all()
    # a dump in TorchRL's pickle-based format is refused, not unpickled
    meta = json.loads((tmp_path / "ckpt" / "replay.json").read_text())
    (tmp_path / "ckpt" / "replay.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "format"}))
    with pytest.raises(ValueError, match="not loaded"):
        make("c").loads(tmp_path / "ckpt")


def test_bytes_per_transition_vs_stacked_layout(tmp_path):
    batch = collector_batch([50], [False])
    batch["pixels"] = torch.zeros(50, 3, 84, 84, dtype=torch.uint8)
    batch["next", "pixels"] = torch.zeros(50, 3, 84, 84, dtype=torch.uint8)
    rb = FrameReplay(1000, stack=3, n_step=3, obs_keys=(), scratch_dir=tmp_path)
    rb.extend_batch(batch)
    frame = 3 * 84 * 84
    assert rb.frame_bytes() == frame
    per_row = rb.bytes_per_row()
    assert frame < per_row < frame + 64
    stacked_drqv2 = 3 * frame  # DrQ-v2 stores the 9-channel stacked observation of every step
    assert per_row / stacked_drqv2 < 0.34


def test_sample_needs_enough_rows(tmp_path):
    rb = FrameReplay(100, stack=3, n_step=3, scratch_dir=tmp_path)
    with pytest.raises(RuntimeError, match="not enough rows"):
        rb.sample(4)
    with pytest.raises(ValueError, match="too small"):
        FrameReplay(7, stack=3, n_step=3, scratch_dir=tmp_path / "x")
