import json

import pytest
import torch
from tensordict import TensorDict

from rlaif.collect import EpisodeMeta, StoreMismatchError, TrajectoryStore

SETTINGS = {"camera": "corner2", "image_size": [8, 8], "frame_stride": 2, "action_repeat": 1}


def _episode(n=4):
    steps = TensorDict({"observation": torch.randn(n, 39), "action": torch.rand(n, 4)}, [n])
    frames = TensorDict({"pixels": torch.randint(0, 255, (3, 3, 8, 8), dtype=torch.uint8),
                         "step": torch.tensor([0, 2, 4])}, [3])
    return TensorDict({"steps": steps, "frames": frames}, [])


def _meta(eid="reach__00000"):
    return EpisodeMeta(eid, "reach", 1, "graded", 0.5, 4, True, 3, 10.0, 0.2, 0.01, 2, [8, 8], "corner2", 1)


def test_roundtrip(tmp_path):
    store = TrajectoryStore(tmp_path, settings=SETTINGS)
    ep = _episode()
    store.write(ep, _meta())
    again = TrajectoryStore(tmp_path, settings=SETTINGS)
    assert again.episode_ids() == ["reach__00000"] and len(again) == 1
    loaded = again.load("reach__00000")
    assert torch.equal(loaded["frames", "pixels"], ep["frames", "pixels"])
    assert torch.equal(loaded["steps", "observation"], ep["steps", "observation"])
    assert again.meta("reach__00000") == _meta()


def test_duplicate_and_missing(tmp_path):
    store = TrajectoryStore(tmp_path, settings=SETTINGS)
    store.write(_episode(), _meta())
    with pytest.raises(FileExistsError):
        store.write(_episode(), _meta())
    with pytest.raises(KeyError, match="no episode"):
        store.load("push__00000")


def test_partial_episode_is_invisible_and_cleared(tmp_path):
    store = TrajectoryStore(tmp_path, settings=SETTINGS)
    half = tmp_path / ".partial" / "reach__00001.abc"
    _episode().memmap(half)  # arrays written, metadata not: what a kill mid-write leaves
    assert len(store) == 0
    store.clear_partial()
    assert not (tmp_path / ".partial").exists()


def test_settings_mismatch_is_an_error(tmp_path):
    TrajectoryStore(tmp_path, settings=SETTINGS)
    with pytest.raises(StoreMismatchError, match="image_size"):
        TrajectoryStore(tmp_path, settings={**SETTINGS, "image_size": [16, 16]})


def test_corrupt_metadata_is_reported(tmp_path):
    store = TrajectoryStore(tmp_path, settings=SETTINGS)
    path = store.write(_episode(), _meta())
    (path / "episode.json").write_text("{not json")
    with pytest.raises(ValueError, match="episode.json"):
        store.meta("reach__00000")
    (tmp_path / "store.json").write_text(json.dumps({"schema": 99, "settings": SETTINGS}))
    with pytest.raises(ValueError, match="schema"):
        TrajectoryStore(tmp_path)
