"""``rlaif compare-rewards``: tasks x seeds x reward types (seed Figures 3-4).

``--preset cpu`` (default) trains the CPU variant (SAC on the 39-dim state with
the pixel reward); ``--preset paper`` trains DrQ-v2 on pixels at the paper's
scale (300K frames; a GPU).

For each task: a reward model per ``--reward-models name=DIR`` entry (``DIR``
may contain ``{task}``); with none given, an oracle-labelled one is trained
here by ``rlaif_recipes.train_reward.run`` (``OUT/reward/TASK_oracle``). The LIV
row uses a compact LIV trained on the same task's episodes (``OUT/liv/TASK``)
unless ``--liv DIR`` is given. Then ``rlaif train-policy`` runs for every
(task, reward, seed) into ``OUT/runs/TASK/REWARD/seedS``; a run with a
``metrics.json`` is skipped, a killed one resumes from its checkpoint, so
rerunning the same command finishes the comparison. ``--workers N`` runs N
of them at a time, each in its own (spawned) process with ``--threads``
torch threads; they are started seed by seed (every task and reward of seed 0
first), so a comparison stopped early has whole seeds.

Writes ``OUT/results.{md,json,csv}`` (final success rate mean ± s.e. over
seeds, and final dense env return), ``OUT/success_curves.png`` (Figure 3)
and ``OUT/frames_strip_TASK.png`` (Figure 4: initial / intermediate / final
frame of seed 0's last evaluation episode per reward).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import rlaif  # noqa: F401  (headless GL backend before torchrl imports mujoco)
import numpy as np

from rlaif_recipes._config import apply_preset, cfg, check_resume, require_dir, start_run
from rlaif_recipes.train_policy import TrainPolicyConfig
from rlaif.agents import REWARDS
from rlaif.envs import get_task

PRESETS: dict[str, dict] = {
    # measured on 2 CPU cores: about 2.5 min per 10K-frame SAC run with a pixel reward
    "cpu": dict(agent="sac", frames=10_000, seed_frames=1000, eval_every=5000, image_size=64, hidden_dim=256,
                batch_size=128, action_repeat=2),
    # the seed paper: DrQ-v2, 300K frames (train-policy's paper preset)
    "paper": dict(agent="drqv2", frames=300_000, seed_frames=4000, eval_every=10_000, image_size=84, hidden_dim=1024,
                  batch_size=256, action_repeat=2),
}


@dataclass
class CompareRewardsConfig:
    """Compare sparse, env, reward-model and LIV rewards for policy learning on a CPU."""

    PRESET_STAGE: ClassVar[str] = "compare-rewards"
    """``--preset P`` at the command line: the defaults are ``rlaif pipeline --preset P``'s compare-rewards settings."""

    out: str = cfg("runs/compare", "output directory")
    tasks: tuple[str, ...] = cfg(("reach",), "Meta-World tasks")
    seeds: tuple[int, ...] = cfg((0, 1, 2), "policy seeds")
    rewards: tuple[str, ...] = cfg(("sparse", "env", "reward_model", "liv"), "reward types (reward_model: one row per "
                                   "--reward-models entry; preference: one row per --online-teachers entry)")
    reward_models: tuple[str, ...] = cfg((), "name=DIR reward-model directories ({task} is replaced); empty: train an oracle one")
    liv: Optional[str] = cfg(None, "LIV reward directory ({task} replaced); default: train a compact LIV per task")
    preset: str = cfg("cpu", "cpu (SAC on state, minutes per run) | paper (DrQ-v2 on pixels, train-policy's paper "
                             "preset: 300K frames, for GPUs); the fields below left unset come from it")
    agent: Optional[str] = cfg(None, "sac (state, the CPU variant) | drqv2; preset cpu sac, paper drqv2")
    frames: Optional[int] = cfg(None, "frames per policy run; preset cpu 10000, paper 300000")
    seed_frames: Optional[int] = cfg(None, "uniform-action frames per run; preset cpu 1000, paper 4000")
    eval_every: Optional[int] = cfg(None, "frames between evaluations; preset cpu 5000, paper 10000")
    eval_episodes: int = cfg(10, "episodes per evaluation")
    final_eval_episodes: Optional[int] = cfg(None, "episodes of each run's final evaluation (default: --eval-episodes)")
    image_size: Optional[int] = cfg(None, "frame side of the reward models (and of drqv2's pixels); preset cpu 64, paper 84")
    camera: Optional[str] = cfg(None, "Meta-World camera of every policy env and of the episodes the oracle reward "
                                      "models and LIVs learn from (default: the --critic-run's, else corner2)")
    hidden_dim: Optional[int] = cfg(None, "policy MLP width; preset cpu 256, paper 1024")
    batch_size: Optional[int] = cfg(None, "replay batch; preset cpu 128, paper 256")
    action_repeat: Optional[int] = cfg(None, "Meta-World steps per env step; preset cpu 2, paper 2")
    alpha_lr: float = cfg(1e-4, "sac: Adam learning rate of the learned temperature, every row (train-policy's "
                                "--alpha-lr)")
    init_alpha: float = cfg(0.1, "sac: the temperature's initial value, every row (train-policy's --init-alpha)")
    reward_episodes: int = cfg(24, "episodes collected to train the oracle reward model / LIV")
    reward_epochs: int = cfg(6, "epochs of the oracle reward model")
    liv_steps: int = cfg(300, "training steps of the compact LIV")
    online_teachers: tuple[str, ...] = cfg(("criticgpt", "oracle"), "preference: teachers, one row each (criticgpt-online "
                                                                    "needs --critic-run)")
    critic_run: Optional[str] = cfg(None, "online, criticgpt: a `rlaif finetune` run directory")
    critic_verdict: str = cfg("scored", "online, criticgpt: generate | scored | binary | direct")
    critic_swap: bool = cfg(True, "online, criticgpt: judge each pair in both orders (cancels position bias)")
    oracle_margin: float = cfg(0.1, "online, oracle: the rule's tie margins (0: PEBBLE's scripted teacher)")
    unsup_frames: int = cfg(0, "online: PEBBLE's state-entropy pre-training frames after the seed phase (the "
                               "rows are then labelled e.g. 'oracle-online (unsup 4000)')")
    oracle_rule: str = cfg("dataset", "online, oracle: dataset | return (PEBBLE's scripted teacher; train-policy's "
                                      "--oracle-rule)")
    oracle_temperature: Optional[float] = cfg(None, "online, oracle, return rule: soft labels at this temperature "
                                                    "(train-policy's --oracle-temperature)")
    online_feedback_window: Optional[int] = cfg(None, "online rows: query candidates from the latest this many "
                                                      "frames of the replay (train-policy's --feedback-window)")
    reward_input: str = cfg("pixels", "online: what the learnt reward reads: pixels | state | state_action "
                                      "(train-policy's --reward-input)")
    teacher_render: str = cfg("steps", "online rows taught by a video critic with a state reward: steps | queries "
                                       "(render only the frames the critic is shown; train-policy's "
                                       "--teacher-render)")
    reward_hidden: int = cfg(256, "online, state inputs: reward MLP width")
    reward_depth: int = cfg(3, "online, state inputs: reward MLP hidden layers")
    reward_lr: float = cfg(3e-4, "online: reward model learning rate")
    reward_batch: int = cfg(32, "online: labelled pairs per reward-model step")
    reward_std: float = cfg(1.0, "with --reward-normalise: every learnt reward's per-step std")
    online_reward_scale: Optional[float] = cfg(None, "online rows: a fixed scale of the ensemble's mean reward "
                                                     "instead of --reward-normalise (train-policy's --reward-scale)")
    online_alpha_end: Optional[float] = cfg(None, "online rows: SAC's temperature scheduled linearly from "
                                                  "--init-alpha to this value over the run instead of learned "
                                                  "(train-policy's --alpha-end)")
    feedback_every: int = cfg(1000, "online: frames between queries (0: spread to the end of the run)")
    feedback_pairs: int = cfg(32, "online: pairs per query")
    feedback_budget: int = cfg(256, "online: labels per run")
    segment: int = cfg(25, "online: env steps per segment")
    segment_stride: int = cfg(1, "online: env steps per segment frame")
    online_epochs: int = cfg(20, "online: most passes over the labels per reward update (train-policy's "
                                 "--reward-epochs)")
    online_fit_frames: Optional[int] = cfg(None, "online: SURF's temporal crop of each segment in the reward "
                                                 "update, frames (train-policy's --reward-fit-frames)")
    reward_normalise: bool = cfg(False, "standardise every learnt reward the agents get (liv, reward_model, "
                                        "preference rows; train-policy's --reward-normalise)")
    workers: int = cfg(1, "policy runs at a time, one process each (a run uses --threads threads)")
    first_seed_only: tuple[str, ...] = cfg((), "rewards run on the first seed only, by their results.json name "
                                                "(e.g. critic-offline,oracle-online: rows the comparison needs once)")
    device: str = cfg("auto", "auto | cpu | cuda (policy networks)")
    threads: int = cfg(1, "torch CPU threads")
    progress: bool = cfg(True, "progress bars")

    def __post_init__(self) -> None:
        apply_preset(self, PRESETS)
        for t in self.tasks:
            get_task(t)
        bad = [r for r in self.rewards if r not in (*REWARDS, "preference")]
        if bad:
            raise ValueError(f"unknown rewards {bad}; valid: {', '.join(REWARDS)}, preference")
        if "preference" in self.rewards:
            from rlaif.reward import TEACHERS

            wrong = [t for t in self.online_teachers if t not in TEACHERS]
            if wrong or not self.online_teachers:
                raise ValueError(f"--online-teachers must name teachers among {', '.join(TEACHERS)}; got "
                                 f"{list(self.online_teachers)}")
            if "criticgpt" in self.online_teachers and not self.critic_run:
                raise ValueError("the critic-online row needs --critic-run DIR (a `rlaif finetune` run)")
        for entry in self.reward_models:
            if "=" not in entry:
                raise ValueError(f"--reward-models entries are name=DIR, got {entry!r}")
        if not self.seeds:
            raise ValueError("--seeds must name at least one seed")
        names = ("env", "sparse", "liv", "critic-online", "oracle-online", "remote-online")
        odd = [r for r in self.first_seed_only if r not in names and not r.endswith("-offline")]
        if odd:
            raise ValueError(f"--first-seed-only names rows by their results.json name ({', '.join(names)}, "
                             f"NAME-offline); got {odd}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        from rlaif.envs.metaworld import check_camera

        if self.camera is None:  # the critic's view, or the default
            self.camera = "corner2"
            if self.critic_run and (Path(self.critic_run) / "critic.json").exists():
                from rlaif.critic.checkpoint import critic_camera

                self.camera = critic_camera(self.critic_run)
        check_camera(self.camera)


def _reward_models(config: CompareRewardsConfig, out: Path, task: str) -> dict[str, str]:
    if config.reward_models:
        models = {}
        for entry in config.reward_models:
            name, path = entry.split("=", 1)
            path = path.format(task=task)
            if not (Path(path) / "model.json").exists():
                raise SystemExit(f"--reward-models {name}={path}: no reward model there (model.json missing)")
            models[name] = path
        return models
    from rlaif_recipes.train_reward import TrainRewardConfig, run as train_reward

    root = out / "reward" / f"{task}_oracle"
    if not (root / "reward_model" / "model.json").exists() or not (root / "metrics.json").exists():
        train_reward(TrainRewardConfig(out=str(root), task=task, image_size=config.image_size, camera=config.camera,
                                       episodes=config.reward_episodes, epochs=config.reward_epochs,
                                       workers=1, progress=config.progress))
    return {"oracle": str(root / "reward_model")}


def _liv(config: CompareRewardsConfig, out: Path, task: str) -> str:
    if config.liv:
        path = config.liv.format(task=task)
        if not (Path(path) / "liv.json").exists():
            raise SystemExit(f"--liv {path}: no LIV reward there (liv.json missing)")
        return path
    from rlaif.collect import RecordingSettings, TrajectoryStore, collect_episodes, plan_episodes
    from rlaif.reward.liv import train_task_liv

    target = out / "liv" / task
    if (target / "liv.json").exists():
        return str(target)
    store_root = out / "reward" / f"{task}_oracle" / "trajectories"  # the oracle reward model's episodes
    if not store_root.exists():
        store_root = out / "liv" / f"{task}_trajectories"
        specs = plan_episodes([task], config.reward_episodes, (0.0, 0.25, 0.5, 0.75, 1.0), 0)
        collect_episodes(str(store_root), specs, settings=RecordingSettings(config.camera, config.image_size, 5, 1),
                         workers=1, progress=config.progress)
    return str(train_task_liv(TrajectoryStore(store_root), task, target, steps=config.liv_steps, seed=0))


def _rows(config: CompareRewardsConfig, out: Path, task: str) -> list[tuple[str, dict]]:
    """(label, train-policy overrides) of every reward row of a task."""
    rows = []
    # only when set, so the runs made before the option resume as they were
    norm = {"reward_normalise": True, "reward_std": config.reward_std} if config.reward_normalise else {}
    for r in config.rewards:
        if r == "reward_model":
            for name, path in _reward_models(config, out, task).items():
                rows.append((f"reward_model ({name})", {"reward": r, "reward_model": path, **norm}))
        elif r == "liv":
            rows.append(("liv (compact)", {"reward": r, "liv": _liv(config, out, task), **norm}))
        elif r == "preference":
            schedule = {"feedback_every": config.feedback_every, "feedback_pairs": config.feedback_pairs,
                        "feedback_budget": config.feedback_budget, "segment": config.segment,
                        "segment_stride": config.segment_stride, "unsup_frames": config.unsup_frames,
                        "reward_epochs": config.online_epochs, "reward_fit_frames": config.online_fit_frames,
                        "reward_input": config.reward_input, "reward_hidden": config.reward_hidden,
                        "reward_depth": config.reward_depth, "reward_lr": config.reward_lr,
                        "reward_batch": config.reward_batch, "teacher_render": config.teacher_render, **norm}
            if config.online_reward_scale is not None:
                schedule["reward_scale"] = config.online_reward_scale
            if config.online_alpha_end is not None:
                schedule["alpha_end"] = config.online_alpha_end
            if config.online_feedback_window is not None:
                schedule["feedback_window"] = config.online_feedback_window
            unsup = f" (unsup {config.unsup_frames})" if config.unsup_frames else ""
            for teacher in config.online_teachers:
                extra = {"critic_run": config.critic_run, "critic_verdict": config.critic_verdict,
                         "critic_swap": config.critic_swap} if teacher == "criticgpt" else {}
                if teacher == "oracle":
                    extra.update(oracle_margin=config.oracle_margin, oracle_rule=config.oracle_rule)
                    if config.oracle_temperature is not None:
                        extra["oracle_temperature"] = config.oracle_temperature
                rows.append((f"{'critic' if teacher == 'criticgpt' else teacher}-online{unsup}",
                             {"reward": r, "teacher": teacher, **schedule, **extra}))
        else:
            rows.append((r, {"reward": r}))
    return rows


def _slug(label: str) -> str:
    return label.replace(" ", "_").replace("(", "").replace(")", "")


def canonical_reward(label: str) -> str:
    """The row's name in ``results.json``'s ``runs``: env, sparse, liv, NAME-offline (a ``--reward-models``
    entry; the critic's is ``critic-offline``), critic-online, oracle-online (with or without ``--unsup-frames``)."""
    if label.startswith("reward_model ("):
        name = label[len("reward_model ("):-1]
        return f"{'critic' if name == 'criticgpt' else name}-offline"
    if label.startswith("liv"):
        return "liv"
    return label.split(" (unsup")[0]  # an online row with unsupervised pre-training is still that teacher's row


def _runs_on(config: CompareRewardsConfig, label: str, seed: int) -> bool:
    return seed == config.seeds[0] or canonical_reward(label) not in config.first_seed_only


def _train_one(policy_config: TrainPolicyConfig) -> str:
    """One policy run (the body of a worker process)."""
    from rlaif_recipes.train_policy import run as train_policy

    train_policy(policy_config)
    return policy_config.out


def _die_with_parent() -> None:
    """Worker initializer: on Linux, SIGKILL this worker when the parent dies, so a parent killed alone leaves no
    run still writing its directory when the command is started again."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _train_pending(config: CompareRewardsConfig, pending: list[TrainPolicyConfig]) -> None:
    """Run every pending policy run, ``config.workers`` at a time: seed by seed, and within a seed the online
    (preference) rows first, since they take longest (the others then fill the second worker). A run that cannot
    resume under its settings (:func:`check_resume`) is refused before any starts."""
    for policy_config in pending:  # a run that cannot resume is refused now, not after the others have run
        check_resume(policy_config, resumes="checkpoint")
    pending = sorted(pending, key=lambda c: (config.seeds.index(c.seed), c.reward != "preference"))  # stable
    if config.workers == 1 or len(pending) <= 1:
        for policy_config in pending:
            _train_one(policy_config)
        return
    import multiprocessing
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    from tqdm.auto import tqdm

    # spawn, not fork: each run builds its own MuJoCo / GL context and torch thread pool
    with ProcessPoolExecutor(config.workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_die_with_parent) as pool:
        futures = {pool.submit(_train_one, dataclasses.replace(c, progress=False)): c.out for c in pending}
        bar = tqdm(total=len(futures), desc="compare-rewards runs", unit="run", disable=not config.progress)
        remaining = set(futures)
        while remaining:
            done, remaining = wait(remaining, return_when=FIRST_EXCEPTION)
            for future in done:
                if future.exception() is not None:
                    for other in remaining:
                        other.cancel()
                    raise RuntimeError(f"policy run {futures[future]} failed (rerun the command to resume the "
                                       f"others)") from future.exception()
                bar.update(1)
        bar.close()


def run(config: CompareRewardsConfig) -> dict:
    from rlaif.eval import plot_feedback_rounds, plot_frames_strip, plot_success_curves
    from rlaif.eval.comparison import comparison_table, last_evals_success, write_comparison

    if "preference" in config.rewards and "criticgpt" in config.online_teachers:
        require_dir("--critic-run", config.critic_run, "critic.json", "pass a `rlaif finetune` output directory")
    out = start_run(config)
    rows = {task: _rows(config, out, task) for task in config.tasks}  # trains the oracle reward models / LIVs

    def run_dir(task: str, label: str, seed: int) -> Path:
        return out / "runs" / task / _slug(label) / f"seed{seed}"

    pending = [TrainPolicyConfig(
        out=str(run_dir(task, label, seed)), task=task, agent=config.agent, preset=config.preset, seed=seed,
        frames=config.frames, seed_frames=config.seed_frames, eval_every=config.eval_every,
        eval_episodes=config.eval_episodes, final_eval_episodes=config.final_eval_episodes,
        image_size=config.image_size, hidden_dim=config.hidden_dim,
        batch_size=config.batch_size, action_repeat=config.action_repeat, alpha_lr=config.alpha_lr,
        init_alpha=config.init_alpha, camera=config.camera, device=config.device,
        threads=config.threads, progress=config.progress, **overrides)
        for seed in config.seeds for task in config.tasks for label, overrides in rows[task]
        if _runs_on(config, label, seed) and not (run_dir(task, label, seed) / "metrics.json").exists()]
    _train_pending(config, pending)

    curves: dict[str, dict[str, list]] = {}
    runs: list[dict] = []
    for task in config.tasks:
        curves[task] = {}
        strips = {}
        for label, _ in rows[task]:
            curves[task][label] = []
            for seed in (s for s in config.seeds if _runs_on(config, label, s)):
                metrics = json.loads((run_dir(task, label, seed) / "metrics.json").read_text())
                curve = [(e["frame"], e["success_rate"]) for e in metrics["evals"]]
                curves[task][label].append(curve)
                runs.append({"task": task, "reward": canonical_reward(label), "label": label, "seed": seed,
                             "frames": metrics["frames"], "final_success": metrics["final_success_rate"],
                             "eval_episodes": metrics["evals"][-1].get("episodes", config.eval_episodes),
                             "last5_success": last_evals_success(curve), "curve": curve,
                             "final_env_return": metrics["evals"][-1]["env_return"],
                             "seconds": metrics.get("seconds", {}),
                             "feedback": metrics.get("feedback", {}).get("rounds")})
                frames_file = run_dir(task, label, seed) / "final_frames.npz"
                if label not in strips and frames_file.exists():
                    strips[label] = np.load(frames_file)["frames"]
        if strips:
            plot_frames_strip(strips, out / f"frames_strip_{task}.png",
                              title=f"{task}: last evaluation episode (seed {config.seeds[0]})")
    online = [r for r in runs if r["feedback"]]
    if online:
        plot_feedback_rounds(online, out / "feedback_rounds.png", title="online feedback, per round")
    plot_success_curves(curves, out / "success_curves.png",
                        title=f"{config.agent}, {config.frames} frames, mean ± s.e. over seeds (n per line)")
    payload = {"config": dataclasses.asdict(config), "results": comparison_table(runs), "runs": runs,
               "curves": curves}
    final_episodes = config.final_eval_episodes or config.eval_episodes
    text = write_comparison(out, payload, f"Final success rate after {config.frames} frames, agent {config.agent}: "
                                          f"mean over the row's seeds of {final_episodes} deterministic evaluation "
                                          f"episodes each, with a bootstrap 95% interval over seeds; the last 5 "
                                          f"evaluations ({config.eval_episodes} episodes each) beside it; each row "
                                          "against the dense reward (ratio), sparse and LIV (differences), paired "
                                          "by seed. Seconds per run are each run's own; their ratio is a cost "
                                          "figure only for runs that ran beside each other (a run copied from a "
                                          "record was timed where it ran).")
    print(text)
    return payload


CONFIG = CompareRewardsConfig
"""What ``rlaif`` parses the command line into before calling :func:`run` (see ``recipes/cli.py``)."""
