"""The policy-learning loop of ``rlaif train-policy``, for any agent, reward and replay of :mod:`rlaif.agents`.

:func:`train_policy_loop` collects with TorchRL's collectors (the uniform seed
phase first), stores each batch in the frame-once replay, updates the agent
every ``update_every`` env steps, evaluates the deterministic policy every
``eval_every_steps`` (success rate, returns, a video), asks an online teacher
when one is given (:class:`~rlaif.reward.OnlineFeedback`: a checkpoint first,
then the query, so a killed round is redrawn identically and answered from the
label cache), and checkpoints (networks, optimisers, replay, counters; no
pickle). Rerun with the same arguments after a kill and it resumes from
``out/checkpoint``.

Example (what the recipe does, in a few lines)::

    env_config = PolicyEnvConfig("reach", reward="env", pixels=False, frame_stack=None)
    agent = make_agent("sac", make_policy_env(env_config, seed=0).action_spec, torch.device("cpu"))
    replay = make_policy_replay("sac", capacity=11_000, scratch="runs/x/replay_scratch")
    counters = train_policy_loop(env_config, agent, replay, "runs/x",
                                 LoopConfig(total_steps=10_000, seed_steps=500, eval_every_steps=2_500))
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from rlaif.agents.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from rlaif.agents.training import PolicyEnvConfig, PolicyEnvFactory, make_policy_collector, make_policy_env

__all__ = ["LoopConfig", "train_policy_loop"]


@dataclass
class LoopConfig:
    """How long :func:`train_policy_loop` runs, how often it updates, evaluates and checkpoints (env steps)."""

    total_steps: int
    seed_steps: int = 1000
    """Uniform-action steps before the first update."""
    eval_every_steps: int = 2500
    update_every: int = 2
    """Env steps per agent update."""
    batch_size: int = 256
    workers: int = 1
    """Collector env processes (``MultiSyncCollector`` when > 1)."""
    frames_per_batch: int = 50
    eval_episodes: int = 10
    final_eval_episodes: int | None = None
    """Episodes of the final evaluation (default: ``eval_episodes``); a state agent's need no rendering."""
    eval_video: bool = True
    """Write an evaluation video (every evaluation for pixel agents, the final one for state agents)."""
    action_repeat: int = 2
    """Meta-World steps per env step: frames = steps x action_repeat, as DrQ-v2 counts them."""
    unsup_steps: int = 0
    """PEBBLE's unsupervised pre-training: env steps after the seed phase in which the agent learns from the
    state-entropy reward (:class:`~rlaif.agents.exploration.StateEntropyReward`) instead of the run's reward;
    the critic is reset when they end. State-based agents only (the entropy is of the stored states)."""
    snapshot_meta: dict | None = None
    """Save the policy at every evaluation into ``OUT/policies`` with this metadata
    (:func:`~rlaif.agents.snapshots.save_policy_snapshot`: the run's task, total frames and action repeat; the
    actor's shape is read off its layers); None: no snapshots."""
    seed: int = 0
    progress: bool = True
    label: str = ""
    """Progress-bar and log label, e.g. ``"sac/env"``."""


def train_policy_loop(env_config: PolicyEnvConfig, agent, replay, out: str | Path, loop: LoopConfig, *,
                      logger=None, feedback=None, device: torch.device = torch.device("cpu"),
                      eval_pixels: bool = False) -> dict:
    """Train ``agent`` (:func:`~rlaif.agents.make_agent`) on ``env_config``'s env until ``loop.total_steps``.

    Args:
        env_config: the training env (its reward is the training reward; with ``feedback`` the replay's
            rewards come from the online reward model instead).
        agent: ``policy``, ``update(batch)``, ``set_step(steps)`` and the checkpoint interface.
        replay: a :class:`~rlaif.agents.FrameReplay` (``frames=True`` with ``feedback``).
        out: run directory: ``checkpoint/``, ``videos/eval_XXXXXXX.mp4``, ``final_frames.npz``.
        loop: the schedule.

    Keyword Args:
        logger: a TorchRL logger (``train/*``, ``eval/*``, ``feedback/*`` scalars, the eval video) or None.
        feedback: an :class:`~rlaif.reward.OnlineFeedback`, already restored with ``load()``, or None.
        device: where the agent updates.
        eval_pixels: evaluate on rendered frames (pixel agents); a state agent is evaluated without rendering,
            and its training-reward return is then only reported when that reward needs no frames.

    Returns:
        The counters: ``steps``, ``updates``, ``episodes_started``, ``resumes``, ``evals`` (one record per
        evaluation: ``success_rate``, ``return``, ``env_return``, ``frame``, ``episodes``), ``fps`` and
        ``seconds`` (wall-clock seconds over every resume: ``total``, and of it ``update`` (agent updates),
        ``feedback`` (teacher rounds: drawing, labelling, the reward model's refit, relabelling) and ``eval``;
        the rest is collection, rendering included).
    """
    out = Path(out)
    ckpt_root = out / "checkpoint"
    entropy = None
    if loop.unsup_steps:
        from rlaif.agents.exploration import StateEntropyReward

        if not hasattr(agent, "reset_critic") or "observation" not in replay.obs_keys:
            raise ValueError("unsupervised pre-training (unsup_steps > 0) needs a state-based agent whose replay "
                             "stores 'observation' (the sac agent); it is not available for drqv2")
        entropy = StateEntropyReward()
    counters = {"steps": 0, "updates": 0, "episodes_started": 0, "resumes": 0, "evals": [], "next_eval": 0}
    latest = latest_checkpoint(ckpt_root)
    if latest is not None:
        counters = load_checkpoint(latest, agent, replay)
        counters["resumes"] += 1
        agent.set_step(counters["steps"])
        print(f"resumed from {latest} at frame {counters['steps'] * loop.action_repeat}")
        if entropy is not None and "entropy" in counters:
            entropy.load_state_dict(counters["entropy"])
    log = logger.log_scalar if logger is not None else (lambda *a, **k: None)
    seconds = counters.setdefault("seconds", {})

    @contextmanager
    def timed(part: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            seconds[part] = seconds.get(part, 0.0) + time.perf_counter() - start

    wall = time.perf_counter()

    def tick() -> None:  # the run's wall-clock total, kept in the counters each checkpoint saves
        nonlocal wall
        now = time.perf_counter()
        seconds["total"] = seconds.get("total", 0.0) + now - wall
        wall = now
    extend_kwargs = {}
    if feedback is not None or env_config.sim_state:
        from rlaif.reward import ORACLE_KEYS

        # the ground truth of each segment, for the logs (and for judging a teacher on the stored states later)
        extend_kwargs = {"extra_keys": ORACLE_KEYS}

    def frame_now() -> int:
        return counters["steps"] * loop.action_repeat

    def ask_teacher() -> None:
        """One feedback round, checkpointed first: a kill during it resumes here and asks nothing twice."""
        tick()
        save_checkpoint(ckpt_root, agent, replay, counters)
        with timed("feedback"):
            record = feedback.query(replay, counters["steps"])
            feedback.save()
        for k, v in record.items():
            if isinstance(v, (int, float)) and k not in ("round", "step"):
                log(f"feedback/{k}", v, step=frame_now())
        print(f"feedback round {record['round']} at frame {frame_now()}: {record['labels_total']} labels, teacher "
              f"agreement {record['teacher_agreement']}, reward held-out agreement {record['heldout_agreement']:.3f}")

    eval_reward = eval_pixels or not env_config.pixels
    eval_env = make_policy_env(env_config, seed=loop.seed + 10_000, pixels=eval_pixels, reward=eval_reward)

    def do_eval(final: bool = False) -> None:
        with timed("eval"):
            _eval(final)

    def _eval(final: bool) -> None:
        from rlaif.eval import evaluate_policy, record_episode

        record = loop.eval_video and (eval_pixels or final)
        episodes = loop.final_eval_episodes or loop.eval_episodes if final else loop.eval_episodes
        metrics, video = evaluate_policy(agent.policy, eval_env, episodes, record=record)
        metrics["episodes"] = episodes
        if not eval_reward:
            metrics["return"] = None
        if record and video is None:  # state-based agent: render one episode for the video / frames strip
            render_env = make_policy_env(env_config, seed=loop.seed + 20_000, pixels=True, reward=False)
            video = record_episode(agent.policy, render_env)
            render_env.close()
        metrics["frame"] = frame_now()
        if loop.snapshot_meta is not None:
            from rlaif.agents.snapshots import SNAPSHOT_DIR, save_policy_snapshot

            save_policy_snapshot(out / SNAPSHOT_DIR, agent.policy, frame=frame_now(),
                                 success_rate=metrics["success_rate"], meta=loop.snapshot_meta)
        counters["evals"].append(metrics)
        for k in ("success_rate", "return", "env_return"):
            if metrics[k] is not None:
                log(f"eval/{k}", metrics[k], step=frame_now())
        if video is not None:
            from rlaif.utils.video import write_video

            write_video(out / "videos" / f"eval_{frame_now():07d}.mp4", video, fps=15)
            if logger is not None:
                logger.log_video("eval/video", torch.from_numpy(video).unsqueeze(0), step=frame_now())
            if final:
                t = video.shape[0]
                np.savez_compressed(out / "final_frames.npz", frames=video[[0, t // 2, t - 1]],
                                    steps=np.array([0, t // 2, t - 1]), success=metrics["success_rate"])

    total = loop.total_steps
    steps_left = total - counters["steps"]
    gen = torch.Generator().manual_seed(loop.seed * 7919 + counters["steps"])
    if counters["steps"] == 0 and not counters["evals"]:
        do_eval()
        counters["next_eval"] = loop.eval_every_steps
    if feedback is not None and len(replay):
        replay.relabel(feedback.reward)  # the saved reward model's labels
        if feedback.due(counters["steps"]):
            ask_teacher()  # a run killed during a round takes it up again before collecting
    if steps_left > 0:
        seed = loop.seed + 100_003 * counters["resumes"]
        factories = [PolicyEnvFactory(env_config, seed + 1000 * i) for i in range(loop.workers)]
        collector = make_policy_collector(factories, agent.policy, frames_per_batch=loop.frames_per_batch,
                                          total_frames=steps_left,
                                          random_frames=max(0, loop.seed_steps - counters["steps"]),
                                          policy_device=device)
        bar = tqdm(total=total * loop.action_repeat, initial=frame_now(), desc=f"train-policy {loop.label}",
                   unit="frame", disable=not loop.progress)
        t0, s0 = time.perf_counter(), counters["steps"]
        last = {}
        for batch in collector:
            batch = batch.to("cpu")
            steps = batch.numel()
            counters["steps"] += steps
            counters["episodes_started"] += int((batch["step_count"] == 0).sum())
            if feedback is not None:
                batch.set(("next", "reward"), feedback.transition_reward(batch))
            replay.extend_batch(batch, **extend_kwargs)
            agent.set_step(counters["steps"])
            if counters["steps"] >= loop.seed_steps:
                unsup = entropy is not None and counters["steps"] < loop.seed_steps + loop.unsup_steps
                if entropy is not None and not unsup and not counters.get("critic_reset"):
                    agent.reset_critic(gen)  # the reward changes from the states' entropy to the run's
                    counters["critic_reset"] = True
                states = replay.stored("observation", max_rows=20_000, generator=gen) if unsup else None
                with timed("update"):
                    for _ in range(max(1, steps // loop.update_every)):
                        sample = replay.sample(loop.batch_size, generator=gen, frames=agent.reads_frames)
                        if unsup:
                            sample.set(("next", "reward"), entropy(sample.get(("next", "observation")), states))
                        last = agent.update(sample.to(device))
                        counters["updates"] += 1
                if unsup:
                    counters["entropy"] = entropy.state_dict()
                    log("train/entropy_reward", float(sample.get(("next", "reward")).mean()), step=frame_now())
                if loop.workers > 1:
                    collector.update_policy_weights_()
            bar.update(steps * loop.action_repeat)
            fps = (counters["steps"] - s0) * loop.action_repeat / max(time.perf_counter() - t0, 1e-9)
            bar.set_postfix(fps=f"{fps:.0f}", sr=counters["evals"][-1]["success_rate"] if counters["evals"] else 0)
            log("train/fps", fps, step=frame_now())
            log("train/reward", float(batch["next", "reward"].mean()), step=frame_now())
            for k, v in last.items():
                log(f"train/{k}", v, step=frame_now())
            if feedback is not None and feedback.due(counters["steps"]) and counters["steps"] < total:
                ask_teacher()
            if counters["steps"] >= counters["next_eval"] or counters["steps"] >= total:
                if counters["steps"] < total:
                    do_eval()
                counters["next_eval"] += loop.eval_every_steps
                counters["fps"] = fps
                tick()
                save_checkpoint(ckpt_root, agent, replay, counters)
            if counters["steps"] >= total:
                break
        collector.shutdown()
        bar.close()
    if not counters["evals"] or counters["evals"][-1]["frame"] != total * loop.action_repeat:
        do_eval(final=True)
    eval_env.close()
    tick()
    return counters
