import pytest

from rlaif.envs import ALL_TASKS, TASKS, TEST_TASKS, TRAIN_TASKS, get_task, task_split


def test_registry_covers_metaworld_v3():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert len(ALL_TASKS) == 50
    assert {t + "-v3" for t in ALL_TASKS} == set(ALL_V3_ENVIRONMENTS)
    assert all(TASKS[t].goal and not TASKS[t].goal.endswith(".") for t in ALL_TASKS)


def test_paper_split():
    assert len(TRAIN_TASKS) == 16 and len(TEST_TASKS) == 5
    assert not set(TRAIN_TASKS) & set(TEST_TASKS)
    assert "plate-slide-side" in TRAIN_TASKS
    assert "button-press-topdown-wall" in TEST_TASKS
    for novel in ("reach", "button-press-wall", "reach-wall", "coffee-button"):
        assert novel not in TRAIN_TASKS
    assert task_split("plate-slide-side") == "train"
    assert task_split("reach-v3") == "test"
    assert task_split("hammer") == "other"


def test_seed_goal_phrase():
    assert get_task("button-press-wall").goal == "bypass a wall and press a button"
    assert get_task("button-press-wall-v3").env_id == "button-press-wall-v3"


def test_unknown_task_lists_close_names():
    with pytest.raises(KeyError) as err:
        get_task("buton-press-wal")
    assert "button-press-wall" in str(err.value)
