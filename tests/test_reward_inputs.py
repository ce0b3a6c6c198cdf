"""The reward model's inputs (pixels, state, state and action), its input contract, PEBBLE's segment-return teacher,
fit-to-accuracy, the reward's scale, and online rounds on a replay that keeps no frames."""

import json

import pytest
import torch
from tensordict import TensorDict

from rlaif.agents.replay import FrameReplay
from rlaif.reward import (
    ORACLE_KEYS, CriticLabeller, FeedbackConfig, OnlineFeedback, PreferenceLoss, ReturnBackend, RewardModel,
    RewardModelConfig, check_reward_input, load_reward_model, make_teacher, save_reward_model,
)
from rlaif.reward.online import train_on_labels


def _steps(n, t, *, pixels=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({"observation": torch.randn(n, t, 39, generator=g), "action": torch.rand(n, t, 4, generator=g)},
                    [n, t])
    if pixels:
        td["pixels"] = torch.randint(0, 255, (n, t, 3, 32, 32), dtype=torch.uint8, generator=g)
    return td


@pytest.mark.parametrize("kind", ["pixels", "state", "state_action"])
def test_each_input_reads_its_keys_trains_and_round_trips(kind, tmp_path):
    torch.manual_seed(0)
    model = RewardModel(RewardModelConfig(channels=4, hidden=16, depth=2, ensemble_size=2, input=kind))
    assert model.in_keys == {"pixels": ["pixels"], "state": ["observation"],
                             "state_action": ["observation", "action"]}[kind]
    steps = _steps(6, 5)
    assert model(steps.clone())["reward"].shape == (6, 5, 1)
    assert model.members(model.input_of(steps)).shape == (2, 6, 5, 1)
    # only what the input names matters: other entries can change freely
    other = steps.clone()
    for k in {"pixels", "observation", "action"} - set(model.in_keys):
        other[k] = torch.zeros_like(other[k])
    torch.testing.assert_close(model.predict(model.input_of(other)), model.predict(model.input_of(steps)))
    # the Bradley-Terry loss learns a preference for segment 1 from this input
    pairs = TensorDict({"segment_0": _steps(16, 5, seed=1), "segment_1": _steps(16, 5, seed=2),
                        "preference": torch.ones(16)}, [16])
    loss = PreferenceLoss(model)
    optim = torch.optim.Adam(model.trainable_parameters(), lr=1e-2)
    for _ in range(30):
        out = loss(pairs)
        optim.zero_grad()
        out["loss_reward"].backward()
        optim.step()
    assert float(out["accuracy"]) == 1.0
    saved = save_reward_model(tmp_path / "rm", model)
    assert json.loads((saved / "model.json").read_text())["config"]["input"] == kind
    loaded = load_reward_model(saved)
    assert loaded.input == kind and check_reward_input(loaded, kind) == kind
    torch.testing.assert_close(loaded.predict(loaded.input_of(steps)), model.predict(model.input_of(steps)))


def test_the_input_contract_refuses_a_mismatched_model(tmp_path):
    with pytest.raises(ValueError, match="input must be one of"):
        RewardModelConfig(input="depth")
    state = RewardModel(RewardModelConfig(hidden=8, depth=1, ensemble_size=1, input="state_action"))
    with pytest.raises(ValueError, match="reads 'state_action' but 'pixels' was asked for"):
        check_reward_input(state, "pixels")
    with pytest.raises(ValueError, match="reads a state of size 39, but this env gives size 12"):
        check_reward_input(state, "state_action", state_dim=12)
    with pytest.raises(ValueError, match="reads 43 features per step"):
        state.predict(torch.zeros(3, 39))  # a state without its action
    with pytest.raises(KeyError, match=r"reads \['observation', 'action'\].*no \['action'\]"):
        state.input_of(TensorDict({"observation": torch.zeros(2, 39)}, [2]))
    # an old model.json without an input is a pixel model
    pix = save_reward_model(tmp_path / "old", RewardModel(RewardModelConfig(channels=4, hidden=8, ensemble_size=1)))
    meta = json.loads((pix / "model.json").read_text())
    del meta["config"]["input"]
    (pix / "model.json").write_text(json.dumps(meta))
    assert load_reward_model(pix).input == "pixels"
    # train-policy refuses a warm start of another input before any work
    from rlaif_recipes.train_policy import TrainPolicyConfig

    saved = save_reward_model(tmp_path / "sa", state)
    with pytest.raises(ValueError, match="pass --reward-input state_action"):
        TrainPolicyConfig(out=str(tmp_path / "run"), reward="preference", reward_model=str(saved), agent="sac")
    with pytest.raises(ValueError, match="reward_input must be one of"):
        TrainPolicyConfig(out=str(tmp_path / "run"), reward="preference", reward_input="rgb", agent="sac")
    assert not (tmp_path / "run").exists()


def _return_segments(rewards):
    """Segments ``[N, T]`` whose per-step dense rewards are ``rewards`` (what the return teacher reads)."""
    r = torch.tensor(rewards, dtype=torch.float32).reshape(len(rewards), -1, 1)
    return TensorDict({"next": {"env_reward": r}, "observation": torch.randn(*r.shape[:2], 39)}, r.shape[:2])


def _three_pairs():
    # pair 0: 1 + 1 < 0 + 3 ; pair 1: equal sums ; pair 2: 2 + 2 > 0.5 + 0.5 (success does not enter)
    return TensorDict({"segment_0": _return_segments([[1, 1], [1, 2], [2, 2]]),
                       "segment_1": _return_segments([[0, 3], [3, 0], [0.5, 0.5]])}, [3])


def test_the_segment_return_teacher_prefers_the_larger_summed_reward():
    pairs = _three_pairs()
    labels = CriticLabeller(ReturnBackend(), pixels_key="observation")(pairs.clone())
    assert labels["preference"].tolist() == [1.0, 0.5, 0.0]
    margin = CriticLabeller(ReturnBackend(equal_margin=1.5), pixels_key="observation")(pairs.clone())
    assert margin["preference"].tolist() == [0.5, 0.5, 0.0]
    noisy = [CriticLabeller(ReturnBackend(mistake_rate=1.0), pixels_key="observation")(pairs.clone())["preference"]
             for _ in range(2)]
    assert noisy[0].tolist() == [0.0, 0.5, 1.0] and torch.equal(noisy[0], noisy[1])  # ties never flip
    teacher = make_teacher("oracle", task="reach", oracle_rule="return", pixels_key="observation")
    assert isinstance(teacher.backend, ReturnBackend) and not teacher.backend.reads_frames
    with pytest.raises(ValueError, match="oracle_rule must be one of"):
        make_teacher("oracle", task="reach", oracle_rule="median")


def test_the_soft_return_teacher_gives_the_probability_and_its_fit_recovers_the_rewards_shape():
    pairs = _three_pairs()
    soft = CriticLabeller(ReturnBackend(temperature=2.0), pixels_key="observation")(pairs.clone())["preference"]
    torch.testing.assert_close(soft, torch.sigmoid(torch.tensor([1.0, 0.0, -3.0]) / 2.0))
    flipped = CriticLabeller(ReturnBackend(temperature=2.0, mistake_rate=1.0), pixels_key="observation")(pairs.clone())
    torch.testing.assert_close(flipped["preference"], 1 - soft)
    assert "temperature=2.0" in ReturnBackend(temperature=2.0).name and "temperature" not in ReturnBackend().name
    teacher = make_teacher("oracle", task="reach", oracle_rule="return", oracle_temperature=5.0, pixels_key="observation")
    assert teacher.backend.temperature == 5.0
    with pytest.raises(ValueError, match="temperature must be > 0"):
        ReturnBackend(temperature=0.0)
    far = TensorDict({"segment_0": _return_segments([[0, 0]]), "segment_1": _return_segments([[500, 500]])}, [1])
    sharp = CriticLabeller(ReturnBackend(temperature=0.1), pixels_key="observation")
    assert sharp(far.clone())["preference"].tolist() == [1.0]
    flip = TensorDict({"segment_0": far["segment_1"], "segment_1": far["segment_0"]}, [1])
    assert sharp(flip.clone())["preference"].tolist() == [0.0]  # exp(10000) would overflow

    # a true per-step reward that is convex in the state (flat far away, steep near the top, as Meta-World's
    # tolerance rewards): the hard verdicts fix only its order, and the tanh-bounded fit compresses the top;
    # the soft labels give it back at 1 / temperature of its scale
    torch.manual_seed(0)
    n, t, temperature = 256, 5, 4.0
    g = torch.Generator().manual_seed(1)

    def steps():
        obs = torch.zeros(n, t, 39)
        obs[..., 0] = torch.randn(n, t, generator=g)  # the one feature the reward reads
        return TensorDict({"observation": obs, "next": {"env_reward": 4 * torch.sigmoid(3 * obs[..., :1])}}, [n, t])

    pairs = TensorDict({"segment_0": steps(), "segment_1": steps()}, [n])
    test = steps()
    truth = test["next", "env_reward"].reshape(-1)

    def fit(backend):
        labelled = CriticLabeller(backend, pixels_key="observation")(pairs.clone())
        model = RewardModel(RewardModelConfig(hidden=32, depth=2, ensemble_size=2, input="state"))
        train_on_labels(model, torch.optim.Adam(model.trainable_parameters(), lr=3e-3), labelled, max_epochs=80,
                        target_accuracy=1.0, batch_size=64, generator=torch.Generator().manual_seed(0))
        learnt = model.predict(model.input_of(test)).reshape(-1).detach()
        slope = float(torch.linalg.lstsq(torch.stack([truth, torch.ones_like(truth)], 1), learnt[:, None]).solution[0])
        return float(torch.corrcoef(torch.stack([learnt, truth]))[0, 1]), slope

    hard_r, _ = fit(ReturnBackend())
    soft_r, soft_slope = fit(ReturnBackend(temperature=temperature))
    assert soft_r > 0.99 and soft_r > hard_r
    assert soft_slope == pytest.approx(1 / temperature, rel=0.15)


def test_soft_labels_count_by_their_direction():
    from rlaif.reward.training import label_agreement

    # the fit's accuracy: a soft label is right when the model's order matches the side it leans to
    model = RewardModel(RewardModelConfig(hidden=8, depth=1, ensemble_size=1, input="state"))
    seg0, seg1 = _steps(4, 3, pixels=False, seed=5), _steps(4, 3, pixels=False, seed=6)
    with torch.no_grad():
        better = (model.predict(model.input_of(seg1)).sum((1, 2)) > model.predict(model.input_of(seg0)).sum((1, 2)))
    soft = torch.where(better, torch.tensor(0.8), torch.tensor(0.3))
    out = PreferenceLoss(model)(TensorDict({"segment_0": seg0, "segment_1": seg1, "preference": soft}, [4]))
    assert float(out["accuracy"]) == 1.0
    out = PreferenceLoss(model)(TensorDict({"segment_0": seg0, "segment_1": seg1, "preference": 1 - soft}, [4]))
    assert float(out["accuracy"]) == 0.0
    agree = label_agreement(torch.tensor([0.9, 0.2, 0.5, 0.6]), torch.zeros(4, dtype=torch.bool),
                            torch.tensor([1.0, 0.0, 1.0, 0.0]))
    assert agree["agreement"] == 0.5 and agree["agreement_where_both_decide"] == pytest.approx(2 / 3)
    assert agree["ties_on_decided"] == 1


def test_fit_to_accuracy_stops_at_the_target_and_at_the_cap():
    torch.manual_seed(0)
    seg0, seg1 = _steps(32, 4, pixels=False, seed=3), _steps(32, 4, pixels=False, seed=4)
    seg1["observation"][..., 0] += 3.0  # segment 1 is better by a feature the model can read
    pairs = TensorDict({"segment_0": seg0, "segment_1": seg1, "preference": torch.ones(32)}, [32])

    def fit(target, cap):
        model = RewardModel(RewardModelConfig(hidden=16, depth=1, ensemble_size=2, input="state"))
        return train_on_labels(model, torch.optim.Adam(model.trainable_parameters(), lr=3e-3), pairs,
                               max_epochs=cap, target_accuracy=target, batch_size=8,
                               generator=torch.Generator().manual_seed(0))

    easy = fit(0.97, 200)
    assert easy["train_accuracy"] >= 0.97 and 1 <= easy["epochs"] < 200
    capped = fit(1.0, 2)
    assert capped["epochs"] == 2


def _state_stream(episodes, length):
    """A collector batch ``[T]`` without frames: episode ``e``'s dense reward is ``e``, its state's first feature
    ``e`` (a state reward can read the episode's quality)."""
    t = episodes * length
    ep, step = torch.arange(t) // length, torch.arange(t) % length
    obs = torch.zeros(t, 39)
    obs[:, 0] = ep.float()
    last = (step == length - 1).view(-1, 1)
    nxt = {"observation": obs, "reward": torch.zeros(t, 1), "env_reward": ep.float().view(-1, 1),
           "success": torch.zeros(t, 1, dtype=torch.bool),
           "info": {"obj_to_target": torch.ones(t, 1), "grasp_success": torch.zeros(t, 1),
                    "near_object": torch.zeros(t, 1)},
           "terminated": torch.zeros(t, 1, dtype=torch.bool), "truncated": last, "done": last}
    return TensorDict({"observation": obs, "action": torch.rand(t, 4), "step_count": step.view(-1, 1), "next": nxt},
                      [t])


def test_online_rounds_on_states_need_no_frames_and_scale_the_reward(tmp_path):
    torch.manual_seed(0)
    rb = FrameReplay(400, frame_key=None, obs_keys=("observation",), stack=1, n_step=1)
    rb.extend_batch(_state_stream(8, 12), extra_keys=ORACLE_KEYS)
    config = FeedbackConfig(first_query=10, every=10, pairs_per_query=16, budget=32, segment=5, max_epochs=50,
                            heldout_pairs=32, batch_size=16, lr=3e-3, normalise=True, reward_std=5.0,
                            selection="disagreement")

    def make():
        model = RewardModel(RewardModelConfig(hidden=32, depth=2, ensemble_size=2, input="state_action"))
        return OnlineFeedback(config, CriticLabeller(ReturnBackend(), cache=tmp_path / "labels.jsonl",
                                                     pixels_key="observation"), tmp_path / "fb", model=model, seed=2)

    fb = make()
    assert fb.keys == ["observation", "action"]  # the teacher reads no frames, the model no pixels
    first = fb.query(rb, 10)
    assert first["selection"] == "uniform"  # PEBBLE's first round, whatever `selection` says
    second = fb.query(rb, 20)
    assert second["selection"] == "disagreement" and second["labels_total"] == 32
    assert set(fb.labelled["segment_0"].keys()) == {"observation", "action"}
    # the standardised reward has std reward_std and mean 0 over the labelled steps
    steps = torch.cat([fb.labelled["segment_0"], fb.labelled["segment_1"]]).reshape(-1)
    r = fb.reward(steps)
    assert abs(float(r.mean())) < 1e-3 and float(r.std()) == pytest.approx(5.0, rel=1e-3)
    assert second["reward_std"] > 0 and second["dense_reward_std"] > 0
    # the labels order the episodes by their reward, and the model learnt it from the state
    assert second["heldout_agreement"] >= 0.9 and second["heldout_teacher_agreement"] >= 0.9
    rows = rb.buffers[0].storage.get(torch.arange(len(rb)))
    torch.testing.assert_close(rows["reward"], torch.where(rows["first"], torch.zeros(len(rb), 1), fb.reward(rows)))
    fb.save()
    restored = make()
    assert restored.load() and restored.labels_used == 32 and restored.norm == fb.norm
    torch.testing.assert_close(restored.reward(rows), fb.reward(rows))
    with pytest.raises(ValueError, match="reward_std must be > 0"):
        FeedbackConfig(reward_std=0.0)


def test_online_reward_with_a_fixed_scale_is_the_scaled_ensemble_mean_and_no_round_moves_the_map(tmp_path):
    torch.manual_seed(0)
    rb = FrameReplay(400, frame_key=None, obs_keys=("observation",), stack=1, n_step=1)
    rb.extend_batch(_state_stream(8, 12), extra_keys=ORACLE_KEYS)
    config = FeedbackConfig(first_query=10, every=10, pairs_per_query=16, budget=32, segment=5, max_epochs=50,
                            heldout_pairs=0, batch_size=16, lr=3e-3, reward_scale=5.0)
    model = RewardModel(RewardModelConfig(hidden=32, depth=2, ensemble_size=2, input="state"))
    fb = OnlineFeedback(config, CriticLabeller(ReturnBackend(), cache=tmp_path / "labels.jsonl",
                                               pixels_key="observation"), tmp_path / "fb", model=model, seed=2)
    rows = rb.buffers[0].storage.get(torch.arange(len(rb)))
    for step in (10, 20):
        record = fb.query(rb, step)
        assert record["reward_norm"] == {"loc": 0.0, "scale": 0.2}
        r = fb.reward(rows)
        torch.testing.assert_close(r, 5.0 * model.predict(model.input_of(rows)))
        assert float(r.abs().max()) <= 5.0  # the tanh bound, scaled
    with pytest.raises(ValueError, match="reward_scale must be > 0"):
        FeedbackConfig(reward_scale=-1.0)


def test_the_schedule_spreads_the_rounds_to_the_end_of_the_run(tmp_path):
    from rlaif_recipes.train_policy import TrainPolicyConfig

    config = TrainPolicyConfig(out=str(tmp_path / "run"), reward="preference", agent="sac", frames=30_000,
                               seed_frames=2000, feedback_every=0, feedback_pairs=64, feedback_budget=512,
                               action_repeat=2, reward_input="state_action", teacher="oracle")
    fc = config.feedback_config()
    rounds = [fc.first_query + i * fc.every for i in range(8)]
    assert fc.first_query == 1000 and rounds[-1] * 2 < 30_000 <= (rounds[-1] + fc.every) * 2 + 2
    assert not config.pixels_needed  # a state reward taught by the oracle renders nothing
    critic_taught = TrainPolicyConfig(out=str(tmp_path / "run"), reward="preference", agent="sac",
                                      reward_input="state_action", teacher="remote", endpoint="http://x",
                                      remote_model="m")
    assert critic_taught.pixels_needed  # the teacher watches the video


def test_a_state_reward_model_appended_to_an_env_that_does_not_render():
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import check_env_specs

    from rlaif.envs import make_metaworld_env
    from rlaif.reward import RewardModelTransform

    torch.manual_seed(0)
    model = RewardModel(RewardModelConfig(hidden=16, depth=1, ensemble_size=2, input="state_action"))
    env = TransformedEnv(make_metaworld_env("reach", from_pixels=False, seed=0), RewardModelTransform(model))
    check_env_specs(env)
    td = env.rollout(4)
    assert "pixels" not in td["next"].keys()
    steps = TensorDict({"observation": td["next", "observation"], "action": td["action"]}, [4])
    torch.testing.assert_close(td["next", "reward"], model.predict(model.input_of(steps)))
    assert not torch.allclose(td["next", "env_reward"], td["next", "reward"])  # the dense reward is kept
    relabelled = RewardModelTransform(model)(td.clone().set(("next", "reward"), torch.zeros(4, 1)))
    torch.testing.assert_close(relabelled["next", "reward"], td["next", "reward"])  # and a batch relabels the same


def test_train_policy_with_a_saved_state_reward_renders_nothing(tmp_path):
    from rlaif_recipes.train_policy import TrainPolicyConfig, run

    model = RewardModel(RewardModelConfig(hidden=16, depth=1, ensemble_size=2, input="state"))
    saved = save_reward_model(tmp_path / "rm", model)
    config = TrainPolicyConfig(out=str(tmp_path / "run"), task="reach", agent="sac", reward="reward_model",
                               reward_model=str(saved), frames=200, seed_frames=100, eval_every=200, eval_episodes=1,
                               hidden_dim=16, batch_size=8, action_repeat=4, progress=False, eval_video=False)
    assert not config.pixels_needed
    result = run(config)
    assert result["frames"] == 200 and result["seconds"]["total"] > 0


def test_a_saved_reward_is_standardised_to_the_chosen_scale(tmp_path):
    from torchrl.envs import RewardScaling

    from rlaif.agents import make_reward_transform

    model = RewardModel(RewardModelConfig(hidden=8, depth=1, ensemble_size=1, input="state"))
    saved = save_reward_model(tmp_path / "rm", model, extra={"reward_norm": {"loc": 0.5, "scale": 0.2}})
    compose = make_reward_transform("reward_model", str(saved), normalise=True, reward_std=5.0)
    scaling = [t for t in compose if isinstance(t, RewardScaling)][0]
    assert float(scaling.loc) == pytest.approx(0.5) and float(scaling.scale) == pytest.approx(0.2 / 5.0)
    out = scaling._apply_transform(torch.tensor([0.5, 0.7]))
    torch.testing.assert_close(out, torch.tensor([0.0, 5.0]))  # one raw std is reward_std


def test_the_env_rewards_are_never_rescaled(tmp_path):
    """--reward-normalise (which the cpu preset sets for its learnt rows) leaves the dense and sparse rewards alone."""
    from rlaif_recipes.train_policy import TrainPolicyConfig, env_config

    for reward in ("env", "sparse"):
        config = TrainPolicyConfig(out=str(tmp_path / reward), reward=reward, agent="sac", reward_normalise=True)
        assert not env_config(config).reward_normalise


def test_a_pair_drawn_twice_in_one_call_is_asked_once(tmp_path):
    calls = []

    class Counting(ReturnBackend):
        def label(self, pairs, hashes, segment_keys, pixels_key):
            calls.extend(hashes)
            return super().label(pairs, hashes, segment_keys, pixels_key)

    def segment(v):
        return TensorDict({"next": {"env_reward": torch.full((1, 2, 1), float(v))}, "observation": torch.full((1, 2, 39), float(v))},
                          [1, 2])

    one = TensorDict({"segment_0": segment(0), "segment_1": segment(1)}, [1])
    pairs = torch.cat([one, one.clone(), TensorDict({"segment_0": segment(2), "segment_1": segment(1)}, [1])])
    out = CriticLabeller(Counting(), cache=tmp_path / "labels.jsonl", pixels_key="observation")(pairs)
    assert out["preference"].tolist() == [1.0, 1.0, 0.0] and len(calls) == 2 == len(set(calls))
    assert len(open(tmp_path / "labels.jsonl").readlines()) == 2


def test_a_fixed_online_scale_replaces_the_online_standardisation_only(tmp_path):
    """--reward-scale maps the online reward by a fixed factor; --reward-normalise then rescales the offline
    rewards alone (compare-rewards passes its --online-reward-scale to the preference rows only)."""
    from rlaif_recipes.compare_rewards import CompareRewardsConfig, _rows
    from rlaif_recipes.train_policy import TrainPolicyConfig

    online = TrainPolicyConfig(out=str(tmp_path / "p"), reward="preference", teacher="oracle", agent="sac",
                               reward_input="state", reward_normalise=True, reward_scale=2.0)
    fb = online.feedback_config()
    assert not fb.normalise and fb.reward_scale == 2.0
    assert TrainPolicyConfig(out=str(tmp_path / "q"), reward="preference", teacher="oracle", agent="sac",
                             reward_input="state", reward_normalise=True).feedback_config().normalise
    config = CompareRewardsConfig(out=str(tmp_path / "c"), tasks=("reach",), rewards=("env", "preference"),
                                  online_teachers=("oracle",), reward_normalise=True, reward_std=5.0,
                                  online_reward_scale=2.0)
    rows = dict(_rows(config, tmp_path / "c", "reach"))
    assert rows["oracle-online"]["reward_scale"] == 2.0 and "reward_scale" not in rows["env"]
