import math

import pytest
import torch
from torchrl.envs import ParallelEnv, SuccessReward, TransformedEnv
from torchrl.envs.utils import check_env_specs

from rlaif.envs import ALL_TASKS, CAMERAS, INFO_KEYS, make_metaworld_env


@pytest.fixture(scope="module")
def pixel_env():
    env = make_metaworld_env("reach", image_size=48, seed=0)
    yield env
    env.close()


def test_specs_and_keys(pixel_env):
    check_env_specs(pixel_env)
    td = pixel_env.rollout(3)
    nxt = td["next"]
    assert nxt["pixels"].dtype == torch.uint8 and nxt["pixels"].shape == (3, 3, 48, 48)
    assert nxt["observation"].dtype == torch.float32 and nxt["observation"].shape == (3, 39)
    assert nxt["success"].dtype == torch.bool and nxt["success"].shape == (3, 1)
    assert torch.equal(nxt["reward"], nxt["env_reward"])
    for k in INFO_KEYS:
        assert nxt["info", k].shape == (3, 1) and nxt["info", k].dtype == torch.float32
    # pixels are not constant: the scene is drawn
    assert nxt["pixels"].float().std() > 10


def test_state_only_env_has_no_pixels():
    env = make_metaworld_env("push", from_pixels=False, seed=1)
    check_env_specs(env)
    assert "pixels" not in env.rollout(2)["next"].keys()
    # render_frame still works on demand, at the env's image size
    assert env.render_frame().shape == (84, 84, 3)
    env.close()


@pytest.mark.parametrize("task", ALL_TASKS)
def test_every_task_steps(task):
    env = make_metaworld_env(task, from_pixels=False, seed=3)
    td = env.rollout(2)
    assert td["next", "observation"].shape == (2, 39)
    assert torch.isfinite(td["next", "env_reward"]).all()
    env.close()


def test_seeding_is_deterministic():
    a = make_metaworld_env("push", from_pixels=False, seed=5)
    b = make_metaworld_env("push", from_pixels=False, seed=5)
    c = make_metaworld_env("push", from_pixels=False, seed=6)
    oa, ob, oc = (e.reset()["observation"] for e in (a, b, c))
    assert torch.equal(oa, ob)
    assert not torch.equal(oa, oc)  # object/goal positions are randomised per seed
    # consecutive resets draw new positions (random_init) ...
    assert not torch.equal(a.reset()["observation"], oa)
    # ... and set_seed replays them
    a.set_seed(5)
    assert torch.equal(a.reset()["observation"], oa)


def test_truncation_at_max_path_length_with_action_repeat():
    env = make_metaworld_env("reach", from_pixels=False, action_repeat=3, seed=0)
    assert env.max_episode_steps == math.ceil(500 / 3)
    td = env.rollout(1000, break_when_any_done=True)
    assert td.shape[0] == env.max_episode_steps
    assert td["next", "truncated"][-1].item() and td["next", "done"][-1].item()
    assert not td["next", "done"][:-1].any()
    assert not td["next", "terminated"].any()


def test_success_is_or_over_action_repeat_substeps():
    env = make_metaworld_env("reach", from_pixels=False, action_repeat=4, seed=0)
    env.reset()
    real_step = env._mw.step
    calls = {"n": 0}

    def step(action):  # success only on the 2nd of 4 sub-steps
        obs, r, te, tr, info = real_step(action)
        calls["n"] += 1
        info = dict(info, success=float(calls["n"] == 2))
        return obs, 1.0, te, tr, info

    env._mw.step = step
    td = env.rand_step(env.reset())
    assert calls["n"] == 4
    assert td["next", "success"].item()
    assert td["next", "env_reward"].item() == pytest.approx(4.0)  # rewards summed over sub-steps


def test_terminate_on_success():
    from rlaif.collect import GradedExpertPolicy

    env = make_metaworld_env("reach", from_pixels=False, seed=0, terminate_on_success=True)
    td = env.rollout(500, GradedExpertPolicy("reach", quality=1.0, seed=0))
    assert td["next", "terminated"][-1].item() and td["next", "success"][-1].item()
    assert td.shape[0] < 500


def test_success_reward_composes():
    env = TransformedEnv(make_metaworld_env("reach", image_size=32, seed=0), SuccessReward())
    check_env_specs(env)
    td = env.rollout(3)
    assert torch.equal(td["next", "reward"], td["next", "success"].float())
    assert "env_reward" in td["next"].keys()  # the dense reward is kept


def test_bad_inputs_are_clear():
    with pytest.raises(KeyError, match="button-press"):
        make_metaworld_env("button-pres")
    with pytest.raises(ValueError, match="corner2"):
        make_metaworld_env("reach", camera="front")
    with pytest.raises(ValueError, match="action_repeat"):
        make_metaworld_env("reach", action_repeat=0)
    assert set(CAMERAS) >= {"corner", "corner2", "topview"}


def _make_reach():
    return make_metaworld_env("reach", image_size=32)


def test_parallel_env():
    env = ParallelEnv(2, _make_reach, mp_start_method="spawn")
    try:
        env.set_seed(0)
        check_env_specs(env)
        td = env.rollout(3)
        assert td["next", "pixels"].shape == (2, 3, 3, 32, 32)
        # the two workers got different seeds, hence different scenes
        assert not torch.equal(td[0]["observation"], td[1]["observation"])
    finally:
        env.close()


def test_bad_actions_and_sizes_raise_clear_errors():
    env = make_metaworld_env("reach", from_pixels=False, seed=0)
    td = env.reset()
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="NaN or infinite"):
            env.step(td.set("action", torch.tensor([0.0, bad, 0.0, 0.0])))
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.step(td.clone().set("action", torch.zeros(3)))
    env.close()
    for bad in ("84", 84.0, True):
        with pytest.raises(TypeError, match="image_size must be an int"):
            make_metaworld_env("reach", image_size=bad)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        make_metaworld_env("reach", image_size=(32, 32, 3))


def test_a_script_that_never_closes_its_env_exits_cleanly():
    """OSMesa's context finaliser must not run after its library is gone (it printed an ignored AttributeError)."""
    import subprocess
    import sys

    code = ("import rlaif\nfrom rlaif.envs import make_metaworld_env\n"
            "env = make_metaworld_env('reach', image_size=32, seed=0)\nprint(env.reset()['pixels'].shape)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "torch.Size([3, 32, 32])" in proc.stdout
    assert "Exception ignored" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
