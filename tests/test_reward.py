import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from rlaif.envs import make_metaworld_env
from rlaif.reward import (
    PreferenceLoss,
    RewardModel,
    RewardModelConfig,
    RewardModelTransform,
    fit_reward_norm,
    load_reward_model,
    save_reward_model,
)


class MeanPixelReward(TensorDictModuleBase):
    """Reward = mean pixel / 255: a known function of the frame (unit tests only)."""

    in_keys, out_keys = ["pixels"], ["reward"]

    def forward(self, td):
        td.set("reward", td.get("pixels").float().mean((-1, -2, -3)).div(255).unsqueeze(-1))
        return td

    def members(self, pixels):
        return pixels.float().mean((-1, -2, -3)).div(255).reshape(1, *pixels.shape[:-3], 1)


def _batch(v0, v1, pref, t=3):
    n = len(pref)
    def seg(vals):
        return torch.stack([torch.full((t, 3, 4, 4), v, dtype=torch.uint8) for v in vals])
    return TensorDict({"segment_0": {"pixels": seg(v0)}, "segment_1": {"pixels": seg(v1)},
                       "preference": torch.tensor(pref)}, [n])


def test_loss_matches_hand_computed_bradley_terry():
    loss = PreferenceLoss(MeanPixelReward())
    batch = _batch([0, 255], [255, 51], [1.0, 0.0])
    # pair 0: R0 = 0, R1 = 3 * 1.0 = 3; y = 1 -> -log sigmoid(3)
    # pair 1: R0 = 3, R1 = 3 * 0.2 = 0.6; y = 0 -> -log(1 - sigmoid(-2.4))
    expected = (-math.log(1 / (1 + math.exp(-3.0))) - math.log(1 - 1 / (1 + math.exp(2.4)))) / 2
    out = loss(batch)
    assert out["loss_reward"].item() == pytest.approx(expected, rel=1e-5)
    assert out["accuracy"].item() == 1.0


def test_ties_train_towards_one_half_and_abstentions_are_ignored():
    loss = PreferenceLoss(MeanPixelReward())
    tie = loss(_batch([0], [255], [0.5]))["loss_reward"].item()
    # BCE with target 0.5 at logit 3: -(0.5 log s(3) + 0.5 log s(-3))
    s = 1 / (1 + math.exp(-3.0))
    assert tie == pytest.approx(-(0.5 * math.log(s) + 0.5 * math.log(1 - s)), rel=1e-5)
    with_nan = loss(_batch([0, 0], [255, 255], [0.5, float("nan")]))["loss_reward"].item()
    assert with_nan == pytest.approx(tie, rel=1e-6)
    with pytest.raises(ValueError, match="abstained"):
        loss(_batch([0], [255], [float("nan")]))


def test_training_learns_a_preference_and_only_members_get_gradients():
    torch.manual_seed(0)
    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=2))
    loss = PreferenceLoss(model)
    bright = torch.full((8, 4, 3, 32, 32), 200, dtype=torch.uint8)
    dark = torch.full((8, 4, 3, 32, 32), 20, dtype=torch.uint8)
    batch = TensorDict({"segment_0": {"pixels": dark}, "segment_1": {"pixels": bright},
                        "preference": torch.ones(8)}, [8])
    opt = torch.optim.Adam(model.trainable_parameters(), lr=1e-2)
    first = loss(batch)["loss_reward"].item()
    for _ in range(30):
        out = loss(batch)
        opt.zero_grad()
        out["loss_reward"].backward()
        opt.step()
    assert out["loss_reward"].item() < 0.5 * first
    td = TensorDict({"pixels": torch.cat([dark[0], bright[0]])}, [8])
    r = model(td)["reward"].squeeze(-1)
    assert (r[4:] > r[:4].max()).all() and r.abs().max() <= 1.0


def test_members_differ_and_checkpoint_roundtrip(tmp_path):
    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=3))
    x = torch.randint(0, 255, (5, 3, 32, 32), dtype=torch.uint8)
    m = model.members(x)
    assert m.shape == (3, 5, 1) and not torch.allclose(m[0], m[1])
    save_reward_model(tmp_path / "rm", model)
    assert torch.allclose(load_reward_model(tmp_path / "rm").members(x), m)
    with pytest.raises(FileNotFoundError, match="not a reward model"):
        load_reward_model(tmp_path)


@pytest.mark.parametrize("size,channels,ensemble", [(84, 16, 3), (64, 8, 2), (33, 8, 1)])
def test_fused_inference_equals_the_members(size, channels, ensemble):
    torch.manual_seed(0)
    model = RewardModel(RewardModelConfig(channels=channels, hidden=16, ensemble_size=ensemble))
    x = torch.randint(0, 256, (2, 3, 3, size, size), dtype=torch.uint8)
    ref = model.vmapped_members(x)
    fast = model.fast_members(x)
    assert fast.shape == ref.shape == (ensemble, 2, 3, 1) and not fast.requires_grad
    assert torch.allclose(fast, ref, atol=1e-5, rtol=1e-5)
    assert torch.allclose(model.predict(x), ref.mean(0), atol=1e-5, rtol=1e-5)
    with torch.no_grad():  # forward without grad takes the cached fused weights; with grad, a live view of them
        assert torch.allclose(model(TensorDict({"pixels": x}, [2, 3]))["reward"], ref.mean(0), atol=1e-5)
    assert model(TensorDict({"pixels": x}, [2, 3]))["reward"].requires_grad
    with pytest.raises(TypeError, match="uint8"):
        model.predict(x.float())


@pytest.mark.parametrize("size,ensemble", [(64, 3), (33, 1)])
def test_grouped_training_pass_equals_the_vmapped_members_with_gradients(size, ensemble):
    torch.manual_seed(0)
    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=ensemble))
    x = torch.randint(0, 256, (2, 4, 3, size, size), dtype=torch.uint8)
    weights = torch.randn(ensemble, 2, 4, 1)  # a loss that weighs every member and frame differently
    grads = []
    for fn in (model.members, model.vmapped_members):
        model.zero_grad(set_to_none=True)
        out = fn(x)
        assert out.shape == (ensemble, 2, 4, 1) and out.requires_grad
        (out * weights).sum().backward()
        grads.append([p.grad.clone() for p in model.trainable_parameters()])
    assert torch.allclose(model.members(x), model.vmapped_members(x), atol=1e-5, rtol=1e-5)
    assert len(grads[0]) == 12 and all(torch.allclose(a, b, atol=1e-5, rtol=1e-4) for a, b in zip(*grads))
    assert any(float(g.abs().sum()) > 0 for g in grads[0])


def test_fused_weights_follow_training_and_loading(tmp_path):
    torch.manual_seed(0)
    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=3))
    x = torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8)
    before = model.predict(x)
    opt = torch.optim.Adam(model.trainable_parameters(), lr=0.05)
    model.members(x).pow(2).sum().backward()
    opt.step()
    after = model.predict(x)  # the in-place update invalidates the cached fused weights
    assert not torch.allclose(after, before) and torch.allclose(after, model.members(x).mean(0), atol=1e-5)
    other = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=3))
    other.predict(x)  # build its cache, then overwrite the weights
    other.load_state_dict(model.state_dict())
    assert torch.allclose(other.predict(x), after, atol=1e-6)
    save_reward_model(tmp_path / "rm", model)  # the saved format has no fused weights in it
    assert set(load_reward_model(tmp_path / "rm").state_dict()) == set(model.state_dict())
    assert torch.allclose(load_reward_model(tmp_path / "rm").predict(x), after, atol=1e-6)


def test_transform_uses_the_fast_path_and_matches_the_members():
    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=3))
    env = TransformedEnv(_env(), RewardModelTransform(model))
    td = env.rollout(3)
    assert torch.allclose(td["next", "reward"], model.members(td["next", "pixels"]).mean(0), atol=1e-5)
    calls = []
    model.predict = lambda px: calls.append(px.shape) or torch.zeros(px.shape[0], 1)
    env.rollout(2)
    assert calls and all(s[0] == 1 for s in calls)


# ------------------------------------------------------------ transform contract
def _env(size=32):
    return make_metaworld_env("reach", image_size=size, seed=0)


def _transformed():
    return TransformedEnv(_env(), RewardModelTransform(MeanPixelReward()))


def test_transform_single_env():
    env = _transformed()
    check_env_specs(env)
    td = env.rollout(3)
    expected = td["next", "pixels"].float().mean((-1, -2, -3)).div(255).unsqueeze(-1)
    assert torch.allclose(td["next", "reward"], expected)
    assert not torch.allclose(td["next", "env_reward"], td["next", "reward"])  # the env's reward is kept


def test_transform_keeps_original_reward_under_a_new_key():
    env = TransformedEnv(make_metaworld_env("reach", image_size=32, seed=0),
                         RewardModelTransform(MeanPixelReward(), original_reward_key="dense"))
    check_env_specs(env)
    td = env.rollout(2)
    assert torch.equal(td["next", "dense"], td["next", "env_reward"])


def test_transform_serial_and_parallel_env():
    for batched in (SerialEnv(2, _env), ParallelEnv(2, _env, mp_start_method="spawn")):
        env = TransformedEnv(batched, RewardModelTransform(MeanPixelReward()))
        try:
            check_env_specs(env)
            td = env.rollout(2)
            assert td["next", "reward"].shape == (2, 2, 1)
            expected = td["next", "pixels"].float().mean((-1, -2, -3)).div(255).unsqueeze(-1)
            assert torch.allclose(td["next", "reward"], expected)
        finally:
            env.close()


def test_transform_composes_and_relabels_a_replay_buffer():
    env = TransformedEnv(_env(), Compose(StepCounter(), RewardModelTransform(MeanPixelReward())))
    check_env_specs(env)
    data = TransformedEnv(_env()).rollout(6)  # env rewards only
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), transform=RewardModelTransform(MeanPixelReward()),
                                batch_size=4)
    rb.extend(data)
    sample = rb.sample()
    expected = sample["next", "pixels"].float().mean((-1, -2, -3)).div(255).unsqueeze(-1)
    assert torch.allclose(sample["next", "reward"], expected)
    # no env at all: call it on a batch
    batch = RewardModelTransform(MeanPixelReward())(data.clone())
    assert torch.allclose(batch["next", "reward"], data["next", "pixels"].float().mean((-1, -2, -3)).div(255)[..., None])


def test_transform_runs_without_grad():
    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=2))
    env = TransformedEnv(_env(), RewardModelTransform(model))
    td = env.rollout(2)
    assert not td["next", "reward"].requires_grad


def test_auc():
    from rlaif.reward.quality import auc

    assert auc([0.1, 0.9, 0.8], [False, True, True]) == 1.0
    assert auc([0.9, 0.1], [False, True]) == 0.0
    assert auc([0.5, 0.5], [True, False]) == 0.5
    assert math.isnan(auc([0.3], [True]))


def test_transform_on_an_env_without_pixels_says_what_to_do():
    from torchrl.envs import TransformedEnv

    from rlaif.envs import make_metaworld_env

    env = TransformedEnv(make_metaworld_env("reach", from_pixels=False, seed=0), RewardModelTransform(RewardModel()))
    with pytest.raises(KeyError, match="from_pixels=True"):
        env.rollout(2)


# ------------------------------------------------------------ standardised rewards
def test_fit_reward_norm_is_the_mean_and_std_over_the_frames_and_seeded():
    frames = torch.randint(0, 256, (50, 3, 4, 4), dtype=torch.uint8)
    def brightness(px):
        return px.float().mean((-1, -2, -3))

    values = brightness(frames)
    norm = fit_reward_norm(brightness, frames, chunk=7)  # chunked: the same statistics
    assert norm == pytest.approx({"loc": float(values.mean()), "scale": float(values.std())}, rel=1e-5)
    assert fit_reward_norm(brightness, frames.reshape(5, 10, 3, 4, 4)) == pytest.approx(norm)  # leading dims flattened
    sub = fit_reward_norm(brightness, frames, max_frames=10, seed=3)
    assert sub == fit_reward_norm(brightness, frames, max_frames=10, seed=3) and sub != norm
    assert fit_reward_norm(lambda px: torch.zeros(px.shape[0]), frames)["scale"] == 1e-6  # a constant is not /0
    with pytest.raises(ValueError, match="no frames"):
        fit_reward_norm(brightness, frames[:0])


def test_a_normalised_policy_env_standardises_the_reward_with_the_saved_norm(tmp_path):
    from rlaif.agents import PolicyEnvConfig, make_policy_env, make_reward_transform

    torch.manual_seed(0)
    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=2))
    save_reward_model(tmp_path / "plain", model)
    with pytest.raises(ValueError, match="no reward_norm"):
        make_reward_transform("reward_model", str(tmp_path / "plain"), normalise=True)
    with pytest.raises(ValueError, match="standardises a learnt reward"):
        PolicyEnvConfig("reach", reward="sparse", reward_normalise=True)
    save_reward_model(tmp_path / "normed", model, extra={"reward_norm": {"loc": 0.25, "scale": 0.02}})
    env = make_policy_env(PolicyEnvConfig("reach", reward="reward_model", reward_path=str(tmp_path / "normed"),
                                          image_size=32, frame_stack=None, reward_normalise=True), seed=0)
    check_env_specs(env)
    td = env.rollout(4)
    raw = model.eval().predict(td["next", "pixels"])
    torch.testing.assert_close(td["next", "reward"], (raw - 0.25) / 0.02, atol=1e-3, rtol=1e-4)
    assert not torch.allclose(td["next", "reward"], raw)


def test_float_frames_before_the_transform_say_what_to_change():
    """TorchRL's ToTensorImage before RewardModelTransform turns the frames to float: the error names the fix, and
    both fixes it names work."""
    from torchrl.envs import ToTensorImage

    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=2))
    env = TransformedEnv(_env(), Compose(ToTensorImage(), RewardModelTransform(model)))
    with pytest.raises(TypeError, match=r"'pixels' as torch.float32.*Append RewardModelTransform before that "
                                        r"transform.*in_key on the uint8 frames"):
        env.rollout(2)
    for fixed in (Compose(RewardModelTransform(model), ToTensorImage()),
                  Compose(ToTensorImage(in_keys=["pixels"], out_keys=["pixels_float"]), RewardModelTransform(model))):
        td = TransformedEnv(_env(), fixed).rollout(2)
        assert td["next", "reward"].shape == (2, 1) and torch.isfinite(td["next", "reward"]).all()
    # the model itself, called on float frames, says the same
    with pytest.raises(TypeError, match="raw uint8 frames.*before ToTensorImage"):
        model.predict(torch.zeros(1, 3, 32, 32))


def test_the_transform_reads_the_models_own_key_moves_devices_and_resets_a_new_reward_key():
    """in_key defaults to the model's input key; the model's inputs go to its device (no GPU here: the meta
    device stands in); a reward written under a new key resets cleanly on an env whose reward spec lacks it."""

    class OnMeta(MeanPixelReward):  # parameters on the meta device: inputs must arrive there
        in_keys = ["rgb"]

        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(1, device="meta"))
            self.seen = None

        def forward(self, td):
            self.seen = td.get("rgb").device
            td.set("reward", torch.zeros(td.shape[0], 1))  # a meta tensor holds no values to copy back
            return td

    model = OnMeta()
    t = RewardModelTransform(model)
    assert t.in_keys == ["rgb"]
    td = TensorDict({"action": torch.zeros(2, 4), "next": {"rgb": torch.zeros(2, 3, 8, 8, dtype=torch.uint8),
                                                            "reward": torch.ones(2, 1)}}, [2])
    out = t(td)
    assert model.seen.type == "meta" and out["next", "reward"].device == torch.device("cpu")
    # a state model's default key is the observation
    assert RewardModelTransform(RewardModel(RewardModelConfig(input="state", hidden=8, depth=1))).in_keys == [
        "observation"]
    # a new reward key, and the env's reward kept under a key the env does not emit: reset and rollout work
    env = TransformedEnv(_env(), RewardModelTransform(MeanPixelReward(), out_key="learned_reward",
                                                      original_reward_key="kept"))
    roll = env.rollout(2)
    assert ("next", "learned_reward") in roll.keys(True) and "kept" not in roll.keys(True)


def test_channels_last_frames_and_another_camera_say_what_to_change(tmp_path):
    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=2))
    hwc = TensorDict({"next": {"pixels": torch.zeros(2, 32, 32, 3, dtype=torch.uint8), "reward": torch.ones(2, 1)}},
                     [2])
    with pytest.raises(ValueError, match=r"channels-first frames \[\.\.\., 3, H, W\].*PermuteTransform"):
        RewardModelTransform(model)(hwc)
    save_reward_model(tmp_path, model, frames={"image_size": 32, "camera": "corner2", "frame_stride": 10})
    loaded = load_reward_model(tmp_path)
    with pytest.raises(ValueError, match=r"camera='corner2' frames, but this env gives camera='topview'"):
        TransformedEnv(make_metaworld_env("reach", image_size=32, camera="topview", seed=0),
                       RewardModelTransform(loaded)).rollout(1)
    td = TransformedEnv(_env(32), RewardModelTransform(loaded)).rollout(2)
    assert td["next", "reward"].shape == (2, 1)


def test_a_broken_reward_model_directory_says_which_file(tmp_path):
    import json

    model = RewardModel(RewardModelConfig(channels=8, hidden=16, ensemble_size=2))
    save_reward_model(tmp_path / "a", model)
    meta = json.loads((tmp_path / "a" / "model.json").read_text())
    meta["config"]["hidden"] = 32  # the weights are of another width
    (tmp_path / "a" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"does not match the architecture.*other shapes.*different models"):
        load_reward_model(tmp_path / "a")
    (tmp_path / "a" / "model.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"model.json is not a reward model's description \(JSONDecodeError"):
        load_reward_model(tmp_path / "a")
    (tmp_path / "a" / "model.json").write_text(json.dumps({"config": {"width": 3}}))
    with pytest.raises(ValueError, match=r"is not a reward model's description \(TypeError"):
        load_reward_model(tmp_path / "a")
