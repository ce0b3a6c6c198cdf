"""Online preference feedback (PEBBLE's loop): segment draws, query selection, rounds, resume after SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import torch
from tensordict import TensorDict

from rlaif.agents.replay import FrameReplay
from rlaif.reward import (
    ORACLE_KEYS, CriticLabeller, FeedbackConfig, OnlineFeedback, OracleBackend, RewardModel, RewardModelConfig,
    load_reward_model,
)
from rlaif.reward.online import select_pairs


def _stream(episodes, length, size=32, seed=0):
    """A collector-like batch ``[T]``: ``episodes`` episodes of ``length`` steps; frame pixel = its step, the red
    channel its episode; episode ``e``'s dense reward is ``e`` and it succeeds from step 3 when ``e`` is odd."""
    g = torch.Generator().manual_seed(seed)
    t_total = episodes * length
    ep = torch.arange(t_total) // length
    step = torch.arange(t_total) % length

    def frames(s):
        px = torch.zeros(t_total, 3, size, size, dtype=torch.uint8)
        px[:, 0] = ep.view(-1, 1, 1).to(torch.uint8)
        px[:, 1] = s.view(-1, 1, 1).to(torch.uint8)
        px[:, 2] = torch.randint(0, 255, (t_total, 1, 1), generator=g).to(torch.uint8)
        return px

    def col(x):
        return x.float().view(-1, 1)

    last = step == length - 1
    nxt = {"pixels": frames(step + 1), "observation": torch.zeros(t_total, 39), "reward": torch.zeros(t_total, 1),
           "env_reward": col(ep), "success": ((ep % 2 == 1) & (step >= 3)).view(-1, 1),
           "info": {"obj_to_target": col(1.0 / (1 + ep)), "grasp_success": torch.zeros(t_total, 1),
                    "near_object": torch.zeros(t_total, 1)},
           "terminated": torch.zeros(t_total, 1, dtype=torch.bool), "truncated": last.view(-1, 1),
           "done": last.view(-1, 1)}
    return TensorDict({"pixels": frames(step), "observation": torch.zeros(t_total, 39), "action": torch.zeros(t_total, 4),
                       "step_count": step.view(-1, 1), "next": nxt}, batch_size=[t_total])


def _replay(episodes=6, length=12, streams=1):
    rb = FrameReplay(400, streams=streams, frame_key="pixels", obs_keys=("observation",), stack=1, n_step=1)
    batch = torch.stack([_stream(episodes, length, seed=s) for s in range(streams)]) if streams > 1 \
        else _stream(episodes, length)
    rb.extend_batch(batch, extra_keys=ORACLE_KEYS)
    return rb


@pytest.mark.parametrize("streams", [1, 2])
def test_sample_segments_are_consecutive_steps_of_one_episode(streams):
    rb = _replay(streams=streams)
    pairs = rb.sample_segments(64, 5, generator=torch.Generator().manual_seed(0), extra_keys=ORACLE_KEYS)
    assert pairs.shape == (64,) and pairs["segment_0", "pixels"].shape == (64, 5, 3, 32, 32)
    for seg in ("segment_0", "segment_1"):
        px = pairs[seg, "pixels"]
        episode, step = px[:, :, 0, 0, 0].long(), px[:, :, 1, 0, 0].long()
        assert (episode == episode[:, :1]).all(), "a segment crosses an episode boundary"
        assert (step.diff(dim=1) == 1).all() and (step[:, 0] >= 1).all(), "not consecutive transitions"
        # the god's-eye keys travel with the frames, under "next"
        torch.testing.assert_close(pairs[seg, "next", "env_reward"].squeeze(-1), episode.float())
    assert pairs["index"].shape == (64, 2)
    # every 3rd step's frame; success at any of its 3 steps (episode e succeeds from step 3 when e is odd)
    strided = rb.sample_segments(64, 6, generator=torch.Generator().manual_seed(1), extra_keys=ORACLE_KEYS,
                                 stride=3, reduce={"success": "max", "env_reward": "mean"})
    px = strided["segment_0", "pixels"]
    episode, step = px[:, :, 0, 0, 0].long(), px[:, :, 1, 0, 0].long()
    assert px.shape[1] == 2 and (step.diff(dim=1) == 3).all()
    # frame j is reached by step `step` (pixel = step + 1 of the transition): its window is steps step-3 .. step-1
    want = ((episode % 2 == 1) & (step - 1 >= 3)).float()
    torch.testing.assert_close(strided["segment_0", "next", "success"].squeeze(-1).float(), want)
    with pytest.raises(ValueError, match="multiple of the stride"):
        rb.sample_segments(4, 5, stride=2)
    with pytest.raises(RuntimeError, match="no episode has 13 stored transitions"):
        rb.sample_segments(4, 13)


@pytest.mark.parametrize("streams", [1, 2])
def test_a_query_window_draws_only_the_latest_episodes(streams):
    rb = _replay(streams=streams)  # 6 episodes of 12 steps per stream, episode e's pixel and reward = e
    pairs = rb.sample_segments(200, 5, generator=torch.Generator().manual_seed(0), window=24)
    episodes = torch.cat([pairs[s, "pixels"][:, :, 0, 0, 0].long() for s in ("segment_0", "segment_1")])
    assert set(episodes.unique().tolist()) == {4, 5}  # the last 24 rows of each stream: its last 2 episodes
    whole = rb.sample_segments(200, 5, generator=torch.Generator().manual_seed(0))
    assert len(whole["segment_0", "pixels"][:, :, 0, 0, 0].unique()) == 6
    with pytest.raises(ValueError, match="must hold one segment"):
        rb.sample_segments(4, 5, window=4)
    with pytest.raises(ValueError, match="feedback window"):
        FeedbackConfig(segment=25, first_query=25, window=10)


def test_select_pairs_follows_b_pref_rules():
    torch.manual_seed(0)
    model = RewardModel(RewardModelConfig(channels=4, hidden=8, ensemble_size=3)).eval()
    with torch.no_grad():  # spread the members' probabilities well beyond float noise
        for p in model.trainable_parameters():
            p.mul_(4.0)
    cand = _replay().sample_segments(40, 4, generator=torch.Generator().manual_seed(1))
    assert select_pairs(model, cand, 8, "uniform").tolist() == list(range(8))
    with torch.no_grad():
        r0 = model.members(cand["segment_0", "pixels"]).squeeze(-1).sum(-1)
        r1 = model.members(cand["segment_1", "pixels"]).squeeze(-1).sum(-1)
    p = torch.sigmoid(r1 - r0)  # (E, N)
    for method, score in (("disagreement", p.std(0)), ("entropy", -(p.mean(0) - 0.5).abs())):
        chosen = select_pairs(model, cand, 8, method)
        rest = torch.ones(40, dtype=torch.bool)
        rest[chosen] = False
        assert score[chosen].min() >= score[rest].max() - 1e-4, method
        assert score.max() - score.min() > 1e-2  # the test separates candidates
    with pytest.raises(ValueError, match="selection must be one of"):
        select_pairs(model, cand, 8, "random")


def test_rounds_spend_the_budget_refit_relabel_and_restore(tmp_path):
    torch.manual_seed(0)
    rb = _replay(episodes=8)
    config = FeedbackConfig(first_query=10, every=10, pairs_per_query=8, budget=12, segment=5, max_epochs=30,
                            target_accuracy=1.0, heldout_pairs=32, batch_size=8, lr=3e-3)
    fb = OnlineFeedback(config, CriticLabeller(OracleBackend(), cache=tmp_path / "labels.jsonl"), tmp_path / "fb",
                        model=RewardModel(RewardModelConfig(channels=4, hidden=16, ensemble_size=2)), seed=3)
    assert not fb.due(9) and fb.due(10)
    first = fb.query(rb, 10)
    assert not fb.due(19) and fb.due(20)
    second = fb.query(rb, 20)
    assert (first["queried"], second["queried"], second["labels_total"]) == (8, 4, 12)  # the budget caps round 2
    assert not fb.due(10_000)
    assert first["teacher_agreement"] == 1.0  # the oracle is the ground truth
    assert len(open(tmp_path / "labels.jsonl").readlines()) == 12
    # the replay now holds the model's reward of each stored frame
    rows = rb.buffers[0].storage.get(torch.arange(len(rb)))
    want = torch.where(rows["first"], torch.zeros(len(rb), 1), fb.reward(rows))
    torch.testing.assert_close(rows["reward"], want)
    # the refit learnt the labels: later episodes (more reward, or success) get more reward
    fb.save()
    restored = OnlineFeedback(config, CriticLabeller(OracleBackend(), cache=tmp_path / "labels.jsonl"),
                              tmp_path / "fb", model=RewardModel(RewardModelConfig(channels=4, hidden=16,
                                                                                   ensemble_size=2)), seed=3)
    assert restored.load() and restored.labels_used == 12 and restored.labelled.shape == (12,)
    torch.testing.assert_close(restored.reward(rows), fb.reward(rows))
    assert [json.loads(x)["round"] for x in open(tmp_path / "fb" / "rounds.jsonl")] == [0, 1]
    assert load_reward_model(tmp_path / "fb" / "state" / "reward_model").config.ensemble_size == 2


def test_normalised_reward_is_standardised_on_the_labelled_frames_keeps_order_and_resumes(tmp_path):
    torch.manual_seed(0)
    rb = _replay(episodes=8)
    config = FeedbackConfig(first_query=10, every=10, pairs_per_query=8, budget=8, segment=5, max_epochs=5,
                            heldout_pairs=0, batch_size=8, lr=3e-3, normalise=True)

    def make():
        return OnlineFeedback(config, CriticLabeller(OracleBackend(), cache=tmp_path / "labels.jsonl"), tmp_path / "fb",
                              model=RewardModel(RewardModelConfig(channels=4, hidden=16, ensemble_size=2)), seed=1)

    fb = make()
    assert fb.reward(TensorDict({"pixels": torch.zeros(2, 3, 32, 32, dtype=torch.uint8)}, [2])).shape == (2, 1)  # identity before any round
    record = fb.query(rb, 10)
    frames = torch.cat([fb.labelled["segment_0", "pixels"], fb.labelled["segment_1", "pixels"]]).flatten(0, 1)
    r = fb.reward(TensorDict({"pixels": frames}, [frames.shape[0]]))
    assert abs(float(r.mean())) < 1e-4 and abs(float(r.std()) - 1.0) < 1e-3  # the 80 labelled frames, all drawn
    raw = fb.model.predict(frames)
    assert record["reward_norm"] == fb.norm and fb.norm["scale"] == pytest.approx(float(raw.std()), rel=1e-5)
    torch.testing.assert_close(r, (raw - fb.norm["loc"]) / fb.norm["scale"])
    rows = rb.buffers[0].storage.get(torch.arange(len(rb)))
    torch.testing.assert_close(rows["reward"], torch.where(rows["first"], torch.zeros(len(rb), 1),
                                                           fb.reward(rows)))  # the relabel is normalised
    fb.save()
    restored = make()
    assert restored.load() and restored.norm == fb.norm
    torch.testing.assert_close(restored.reward(rows), fb.reward(rows))
    final = fb.save_final(tmp_path / "final")
    assert json.loads((final / "model.json").read_text())["reward_norm"] == fb.norm


def test_feedback_config_refuses_bad_schedules():
    with pytest.raises(ValueError, match="comes before one segment"):
        FeedbackConfig(first_query=10, segment=25)
    with pytest.raises(ValueError, match="selection must be one of"):
        FeedbackConfig(selection="greedy")
    with pytest.raises(ValueError, match="budget must be >= 1"):
        FeedbackConfig(budget=0)
    with pytest.raises(ValueError, match=r"fit_frames must lie in \[1, 5\]"):
        FeedbackConfig(segment=25, frame_stride=5, first_query=25, fit_frames=6)


def test_temporal_crop_cuts_consecutive_windows_independently_per_segment():
    from rlaif.reward.training import preference_epoch, temporal_crop

    n, t = 64, 6
    steps = torch.arange(t, dtype=torch.uint8).reshape(1, t, 1, 1, 1).expand(n, t, 3, 4, 4)
    pairs = TensorDict({"segment_0": {"pixels": steps.clone()}, "segment_1": {"pixels": steps + 10},
                        "preference": torch.rand(n)}, [n])
    out = temporal_crop(pairs, 3, torch.Generator().manual_seed(0))
    first = {}
    for seg, base in (("segment_0", 0), ("segment_1", 10)):
        x = out[seg, "pixels"][:, :, 0, 0, 0].long() - base  # (n, 3): the steps each window holds
        assert x.shape == (n, 3) and bool((x[:, 1:] - x[:, :-1] == 1).all())  # consecutive frames
        assert set(x[:, 0].tolist()) == {0, 1, 2, 3}  # every start occurs
        first[seg] = x[:, 0]
    assert not torch.equal(first["segment_0"], first["segment_1"])  # the two segments are cut independently
    torch.testing.assert_close(out["preference"], pairs["preference"])
    assert torch.equal(temporal_crop(pairs, 6, torch.Generator())["segment_0", "pixels"], steps)  # whole: unchanged
    model = RewardModel(RewardModelConfig(channels=4, hidden=8, ensemble_size=2))
    with pytest.raises(ValueError, match="crop must be >= 1 frame"):
        preference_epoch(model, torch.optim.Adam(model.trainable_parameters()), pairs, batch_size=8,
                         generator=torch.Generator(), crop=0)


# ------------------------------------------------------- the recipe, with a remote teacher killed mid-query
class _Teacher(BaseHTTPRequestHandler):
    """An OpenAI-compatible endpoint: 'Answer: 2' to the first ``answer_limit`` requests, then it hangs."""

    requests = 0
    answer_limit = 10 ** 9
    lock = threading.Lock()

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers["Content-Length"]))
        with _Teacher.lock:
            _Teacher.requests += 1
            n = _Teacher.requests
        if n > _Teacher.answer_limit:
            time.sleep(120)  # the process is killed while it waits
            return
        self.reply("Trajectory 2 gets closer. Answer: 2")

    def reply(self, content):
        body = json.dumps({"choices": [{"message": {"content": content}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture()
def teacher():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Teacher)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    _Teacher.requests, _Teacher.answer_limit = 0, 10 ** 9
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()


ONLINE = ["--task", "reach", "--agent", "sac", "--reward", "preference", "--teacher", "remote", "--remote-model", "t",
          "--frames", "800", "--seed-frames", "200", "--feedback-every", "200", "--feedback-pairs", "8",
          "--feedback-budget", "24", "--segment", "20", "--teacher-batch", "4", "--heldout-pairs", "16",
          "--action-repeat", "4", "--eval-every", "400", "--image-size", "32", "--hidden-dim", "32",
          "--batch-size", "16", "--eval-episodes", "1", "--final-eval-episodes", "1", "--no-progress", "--no-eval-video",
          "--segment-stride", "1", "--reward-fit-frames", "none", "--reward-epochs", "20"]  # not the cpu preset's


def _cmd(out, endpoint, *extra):
    return [sys.executable, "-m", "rlaif_recipes.cli", "train-policy", "--out", str(out), "--endpoint", endpoint, *ONLINE,
            *extra]


class _FailingTeacher(_Teacher):
    """An endpoint that answers 'Answer: 2' to odd requests and fails even ones with HTTP 500 (``all_fail``: every
    request)."""

    requests = 0
    all_fail = False
    lock = threading.Lock()

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers["Content-Length"]))
        with _FailingTeacher.lock:
            _FailingTeacher.requests += 1
            n = _FailingTeacher.requests
        if _FailingTeacher.all_fail or n % 2 == 0:
            self.send_error(500, "overloaded")
            return
        self.reply("Answer: 2")


def test_a_failing_remote_teacher_abstains_and_the_round_learns_from_the_rest(tmp_path):
    from rlaif.reward import RemoteBackend

    server = ThreadingHTTPServer(("127.0.0.1", 0), _FailingTeacher)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/v1"
    try:
        torch.manual_seed(0)
        rb = _replay(episodes=8)
        config = FeedbackConfig(first_query=10, every=10, pairs_per_query=8, budget=16, segment=5, max_epochs=5,
                                heldout_pairs=16, batch_size=8, selection="uniform")

        def feedback(root):
            backend = RemoteBackend(url, "t", task="reach", max_retries=0, concurrency=1)
            return OnlineFeedback(config, CriticLabeller(backend, cache=root / "labels.jsonl"), root / "fb",
                                  model=RewardModel(RewardModelConfig(channels=4, hidden=16, ensemble_size=2)),
                                  seed=1)

        _FailingTeacher.requests, _FailingTeacher.all_fail = 0, False
        fb = feedback(tmp_path / "half")
        before = {k: v.clone() for k, v in fb.model.state_dict().items()}
        record = fb.query(rb, 10)
        # half the requests failed: those pairs are abstentions, kept as NaN, and the fit used the others
        assert record["queried"] == 8 and record["abstained"] == 4 and record["label_mean"] == 1.0
        assert int(torch.isnan(fb.labelled["preference"]).sum()) == 4 and record["fit_epochs"] >= 1
        assert any(not torch.equal(before[k], v) for k, v in fb.model.state_dict().items())
        # a teacher that fails on everything: the round is logged, nothing is fit, the reward is unchanged
        _FailingTeacher.requests, _FailingTeacher.all_fail = 0, True
        mute = feedback(tmp_path / "mute")
        frozen = {k: v.clone() for k, v in mute.model.state_dict().items()}
        record = mute.query(rb, 10)
        assert record["abstained"] == 8 and record["fit_epochs"] == 0 and record["label_mean"] is None
        assert all(torch.equal(frozen[k], v) for k, v in mute.model.state_dict().items())
        assert not mute.due(15) and mute.due(20)  # the schedule goes on: the next round comes as planned
    finally:
        server.shutdown()


@pytest.mark.parametrize("reward_input", ["pixels", "state_action"])
def test_online_run_killed_mid_query_resumes_without_asking_twice(tmp_path, teacher, reward_input):
    """The teacher watches the video either way; the reward model reads the frames or the state and action."""
    out = tmp_path / "run"
    extra = ("--reward-input", reward_input, "--reward-hidden", "32", "--reward-depth", "2")
    # rounds at env steps 50, 100, 150 (8 pairs each, asked 4 at a time); the teacher hangs on request 13:
    # round 0 done (8), round 1's first batch answered and cached (4), its second batch in flight
    _Teacher.answer_limit = 12
    proc = subprocess.Popen(_cmd(out, teacher, *extra), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "OPENAI_API_KEY": ""})
    deadline = time.time() + 240
    while _Teacher.requests < 16 and time.time() < deadline:  # the whole second batch is waiting
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        time.sleep(0.2)
    time.sleep(0.5)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    cached = [json.loads(x) for x in open(out / "feedback" / "labels.jsonl")]
    assert len(cached) == 12
    asked_before = _Teacher.requests
    _Teacher.answer_limit = 10 ** 9
    done = subprocess.run(_cmd(out, teacher, *extra), capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OPENAI_API_KEY": ""})
    assert done.returncode == 0, done.stderr[-3000:]
    # after the resume the teacher is asked only about the pairs it had not answered (the rest of round 1, round 2);
    # a pair drawn twice is asked once (the uniform draws of so small a replay may repeat one)
    lines = [json.loads(x) for x in open(out / "feedback" / "labels.jsonl")]
    assert len({x["hash"] for x in lines}) == len(lines) > 12
    assert _Teacher.requests - asked_before == len(lines) - 12
    metrics = json.loads((out / "metrics.json").read_text())
    rounds = metrics["feedback"]["rounds"]
    assert [r["round"] for r in rounds] == [0, 1, 2] and metrics["feedback"]["labels"] == 24
    calls = [r["teacher_calls"] for r in rounds]
    # the resumed round 1 took the answers cached before the kill (12 less round 0's) from the cache
    assert sum(calls) == len(lines) - (12 - calls[0]) and calls[1] < 8
    assert all(r["label_mean"] == 1.0 for r in rounds)  # every label is the teacher's 'Answer: 2'
    assert metrics["resumes"] == 1 and metrics["frames"] == 800
    assert load_reward_model(out / "reward_model").input == reward_input  # the final reward, reusable
    scalars = out / "logs" / "train_policy" / "scalars" / "feedback"
    assert (scalars / "heldout_agreement.csv").exists() and (scalars / "seconds_per_label.csv").exists()


def test_online_arguments_are_checked_before_any_work(tmp_path):
    from rlaif_recipes.train_policy import TrainPolicyConfig

    with pytest.raises(ValueError, match="--teacher criticgpt needs --critic-run"):
        TrainPolicyConfig(out=str(tmp_path / "a"), reward="preference", teacher="criticgpt")
    with pytest.raises(ValueError, match="teacher must be one of"):
        TrainPolicyConfig(out=str(tmp_path / "a"), reward="preference", teacher="human")
    with pytest.raises(ValueError, match="comes before one segment"):
        TrainPolicyConfig(out=str(tmp_path / "a"), reward="preference", feedback_start=20, segment=25)
    with pytest.raises(ValueError, match="--teacher remote needs --endpoint"):
        TrainPolicyConfig(out=str(tmp_path / "a"), reward="preference", teacher="remote")
    with pytest.raises(ValueError, match="--feedback-window 40 frames holds less than one segment"):
        TrainPolicyConfig(out=str(tmp_path / "a"), reward="preference", segment=25, action_repeat=2, feedback_window=40)
    assert TrainPolicyConfig(out=str(tmp_path / "a"), reward="preference", segment=25, action_repeat=2,
                             feedback_window=5000).feedback_config().window == 2500
    critic = tmp_path / "critic"  # a critic fine-tuned on another view than the env's
    critic.mkdir()
    (critic / "critic.json").write_text(json.dumps({"backbone": "compact", "path": "x", "camera": "corner3"}))
    with pytest.raises(ValueError, match=r"fine-tuned on corner3 frames but --camera is 'corner2'"):
        TrainPolicyConfig(out=str(tmp_path / "a"), reward="preference", teacher="criticgpt", critic_run=str(critic))
    TrainPolicyConfig(out=str(tmp_path / "a"), reward="preference", teacher="criticgpt", critic_run=str(critic),
                      camera="corner3")  # the same view is accepted
    oracle = TrainPolicyConfig(out=str(tmp_path / "a"), agent="sac", reward="preference", teacher="oracle",
                               reward_input="state", teacher_render="queries")
    assert not oracle.renders_queries and not oracle.pixels_needed  # the oracle watches nothing: nothing to render
    with pytest.raises(ValueError, match="teacher_render must be steps or queries"):
        TrainPolicyConfig(out=str(tmp_path / "a"), reward="preference", teacher_render="later")
    assert not (tmp_path / "a").exists()


def test_a_video_teacher_of_a_state_reward_leaves_the_run_unrendered(tmp_path, teacher):
    """--teacher-render queries: the env renders no step, the replay keeps simulator states, and the teacher is
    asked about frames rendered from them."""
    from rlaif_recipes.train_policy import TrainPolicyConfig

    extra = ("--reward-input", "state", "--teacher-render", "queries", "--frames", "600", "--feedback-budget", "16")
    config = TrainPolicyConfig(out=str(tmp_path / "x"), agent="sac", reward="preference", teacher="remote",
                               endpoint=teacher, remote_model="t", reward_input="state", teacher_render="queries")
    assert not config.pixels_needed
    asked = _Teacher.requests
    done = subprocess.run(_cmd(tmp_path / "run", teacher, *extra), capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OPENAI_API_KEY": ""})
    assert done.returncode == 0, done.stderr[-3000:]
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["feedback"]["labels"] == 16 and _Teacher.requests - asked == 16
    assert all(r["label_mean"] == 1.0 for r in metrics["feedback"]["rounds"])


class _FrameTeacher:
    """Prefers the segment whose shown frames are brighter (a teacher that reads the video, for one component)."""

    name = "brightness"
    reads_frames = True
    num_frames = 3

    def label(self, pairs, hashes, segment_keys, pixels_key):
        from rlaif.reward.labeller import Label

        b0, b1 = (pairs.get((k, pixels_key)).float().mean((1, 2, 3, 4)) for k in segment_keys)
        return [Label(1.0 if y > x else 0.0, "") for x, y in zip(b0.tolist(), b1.tolist())]


def test_a_video_teacher_is_shown_frames_rendered_from_stored_states_equal_to_the_envs(tmp_path):
    """--teacher-render queries: the frames a video teacher is shown of a queried pair, rendered once per distinct
    replay row from the stored simulator states, are the frames the env rendered at those steps."""
    from rlaif.agents.training import PolicyEnvConfig, make_policy_env, make_policy_replay
    from rlaif.envs import StateRenderer
    from rlaif.reward.online import draw_segment_pairs

    env = make_policy_env(PolicyEnvConfig("reach", reward="env", pixels=True, image_size=32, action_repeat=2,
                                          sim_state=True), seed=0)
    replay = make_policy_replay("sac", 200, frames=True, states=True, sim_state=True, scratch=tmp_path / "rb")
    torch.manual_seed(0)
    for _ in range(2):  # two episodes of 40 steps
        replay.extend_batch(env.rollout(40, break_when_any_done=False), extra_keys=ORACLE_KEYS)
    config = FeedbackConfig(segment=12, frame_stride=2, pairs_per_query=6, budget=6, every=10, first_query=40,
                            heldout_pairs=0)
    model = RewardModel(RewardModelConfig(hidden=8, depth=1, ensemble_size=2, input="state"))
    renderer = StateRenderer("reach", image_size=32)
    feedback = OnlineFeedback(config, CriticLabeller(_FrameTeacher()), tmp_path / "fb", model=model,
                              renderer=renderer)
    assert "pixels" not in feedback.keys and feedback.shown_frames == 3  # the backend's own frame count
    pairs = draw_segment_pairs(replay, 6, 12, stride=2, generator=torch.Generator().manual_seed(1),
                               keys=["pixels", *model.in_keys])
    shown = feedback.shown(replay, pairs)
    at = torch.linspace(0, 5, 3).round().long()  # 3 of the segment's 6 frames, as CriticGPTBackend picks them
    for seg in ("segment_0", "segment_1"):
        assert shown[seg, "pixels"].shape == (6, 3, 3, 32, 32)
        assert torch.equal(shown[seg, "pixels"], pairs[seg, "pixels"][:, at])
    calls = []
    renderer_calls = feedback.renderer
    feedback.renderer = lambda states: calls.append(states.shape[0]) or renderer_calls(states)
    record = feedback.query(replay, step=80)  # the round asks the teacher about rendered frames only
    assert record["queried"] == 6 and record["teacher_calls"] == 6 and calls[0] <= 6 * 2 * 3
    assert record["render_seconds"] > 0
    with pytest.raises(IndexError, match="outside the rows"):
        replay.rows(torch.tensor([10_000]), ["sim_state"])
    with pytest.raises(ValueError, match="shown_frames 5 is not the teacher's 3"):
        OnlineFeedback(config, CriticLabeller(_FrameTeacher()), tmp_path / "fb3", model=model, renderer=renderer,
                       shown_frames=5)
    framed = make_policy_replay("sac", 200, frames=True, states=True, scratch=tmp_path / "rb2")  # no states kept
    with pytest.raises(ValueError, match="build it with sim_state=True"):
        feedback.shown(framed, pairs)
    with pytest.raises(ValueError, match="watches the video"):
        OnlineFeedback(config, CriticLabeller(OracleBackend(), pixels_key="observation"), tmp_path / "fb2",
                       model=model, renderer=renderer)
    renderer.close()
