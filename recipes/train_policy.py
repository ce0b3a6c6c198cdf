"""``rlaif train-policy``: DrQ-v2 on pixels (or SAC on state) with any reward (seed §3.4, Figures 3-4).

Steps: build the env (``make_metaworld_env`` + ``StepCounter`` + the reward:
``env`` dense, ``sparse`` success (TorchRL ``SuccessReward``),
``reward_model`` (a ``rlaif train-reward`` model through
``RewardModelTransform``) or ``liv`` (a compact LIV reward saved by
``save_liv``); for DrQ-v2 also ``CatFrames`` for the policy's frame stack) ->
collect with TorchRL's ``Collector`` (``MultiSyncCollector`` for several
workers; the first ``seed_frames`` with uniform actions) -> store each frame
once in :class:`~rlaif.agents.FrameReplay` -> update every ``update_every``
steps -> evaluate every ``eval_every`` frames (``eval_episodes`` episodes with
the deterministic policy: success rate, returns, a video) -> checkpoint.

``--agent drqv2`` is the paper's agent; ``--agent sac`` is the CPU variant
(RL-VLM-F's protocol): SAC on the 39-dim state, the reward still computed on
rendered frames. ``--preset paper`` is DrQ-v2's Meta-World setting (300K
frames, 84x84, frame stack 3, action repeat 2, batch 256, n-step 3, lr 1e-4,
4000 seed frames): per run 150K env steps rendered at 84x84 and 73K updates
at batch 256. On this project's 2-core CPU one such update takes ~3-7 s
(``benchmarks/bench_drqv2.py``), i.e. days per run: a GPU job (CUDA, EGL
rendering; its cost on a GPU has not been measured, as of 2026-12-18).
``--preset cpu`` (the default) shrinks everything to fit this machine: the cpu
pipeline's policy runs, SAC on the state for 10K frames. Flags override the
preset. The paper preset's replay holds the whole run (160K frames, ~3.4 GB
of memmap at 84x84) and each checkpoint copies it.

"Frames" count env frames as DrQ-v2 does: env steps x ``action_repeat``.

Writes ``OUT/logs`` (TorchRL CSV; TensorBoard / W&B with ``--logger``),
``OUT/videos/eval_XXXXXXX.mp4``, ``OUT/metrics.json`` (eval history, final
success), ``OUT/final_frames.npz`` (initial / middle / final frame of the last
evaluation episode) and ``OUT/checkpoint/`` (networks, optimizers, schedule
step, replay buffer, counters; a SIGKILLed run resumes from it).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import rlaif  # noqa: F401  (headless GL backend before torchrl imports mujoco)
import numpy as np
import torch

from rlaif_recipes._config import apply_preset, cfg, start_run
from rlaif.agents import (
    AGENTS, REWARDS, LoopConfig, PolicyEnvConfig, make_agent, make_policy_env, make_policy_replay, saved_reward_norm,
    train_policy_loop,
)
from rlaif.envs import get_task
from rlaif.utils.logging import LOGGERS, make_logger

PRESETS: dict[str, dict] = {
    # DrQ-v2's Meta-World configuration (facebookresearch/drqv2 cfgs, the seed paper's 300K).
    "paper": dict(frames=300_000, image_size=84, frame_stack=3, action_repeat=2, batch_size=256, seed_frames=4000,
                  update_every=2, n_step=3, lr=1e-4, feature_dim=50, hidden_dim=1024, std_steps=100_000,
                  eval_every=10_000, eval_episodes=10, replay_capacity=160_000, frames_per_batch=2),
    # Small enough for 2 CPU cores: a few thousand frames at 64x64.
    "cpu": dict(frames=20_000, image_size=64, frame_stack=3, action_repeat=2, batch_size=128, seed_frames=2000,
                update_every=2, n_step=3, lr=3e-4, feature_dim=50, hidden_dim=256, std_steps=10_000,
                eval_every=5_000, eval_episodes=10, replay_capacity=200_000, frames_per_batch=50),
}


@dataclass
class TrainPolicyConfig:
    """Train a policy on one Meta-World task with the env, sparse, reward-model or LIV reward."""

    PRESET_STAGE: ClassVar[str] = "train-policy"
    """``--preset P`` at the command line: the defaults are those of the policy runs of ``rlaif pipeline --preset P``."""

    out: str = cfg("runs/policy", "output directory")
    task: str = cfg("reach", "Meta-World task")
    reward: str = cfg("reward_model", "reward the learner gets: env | sparse | reward_model | liv | preference (a reward "
                                      "model learnt during training from the teacher's labels on the agent's own "
                                      "segments, PEBBLE)")
    reward_model: Optional[str] = cfg(None, "reward_model: directory written by `rlaif train-reward` (OUT/reward_model); "
                                            "online: its warm start (default: a fresh ensemble)")
    liv: Optional[str] = cfg(None, "liv: directory written by rlaif.reward.liv.save_liv")
    agent: str = cfg("drqv2", "drqv2 (pixels, the paper) | sac (39-dim state, pixel reward: the CPU variant)")
    preset: str = cfg("cpu", "cpu | paper (DrQ-v2 Meta-World scale): the fields left unset (None) come from it "
                             "(PRESETS); at the command line --preset also sets the pipeline's policy-run fields")
    seed: int = cfg(0, "seed of the env, networks and replay sampling")
    frames: Optional[int] = cfg(None, "training budget in env frames (steps x action_repeat)")
    image_size: Optional[int] = cfg(None, "frame side (pixels for the policy and the reward model)")
    frame_stack: Optional[int] = cfg(None, "drqv2: frames stacked in the observation; preset cpu 3, paper 3")
    action_repeat: Optional[int] = cfg(None, "Meta-World steps per env step")
    batch_size: Optional[int] = cfg(None, "replay batch per update")
    seed_frames: Optional[int] = cfg(None, "frames of uniform random actions before learning")
    update_every: Optional[int] = cfg(None, "env steps per update; preset cpu 2, paper 2")
    n_step: Optional[int] = cfg(None, "drqv2: n of the n-step return (sac: 1); preset cpu 3, paper 3")
    lr: Optional[float] = cfg(None, "Adam learning rate; preset cpu 0.0003, paper 0.0001")
    feature_dim: Optional[int] = cfg(None, "drqv2: trunk feature size; preset cpu 50, paper 50")
    hidden_dim: Optional[int] = cfg(None, "hidden width (drqv2 actor/critic; sac MLPs)")
    std_steps: Optional[int] = cfg(None, "drqv2: env steps of the exploration std schedule linear(1.0 -> 0.1); preset cpu 10000, paper 100000")
    eval_every: Optional[int] = cfg(None, "frames between evaluations (and checkpoints)")
    eval_episodes: Optional[int] = cfg(None, "episodes per evaluation (deterministic policy)")
    final_eval_episodes: Optional[int] = cfg(None, "episodes of the final evaluation (default: --eval-episodes; "
                                                   "a sac agent's are not rendered)")
    replay_capacity: Optional[int] = cfg(None, "frames kept in the replay buffer; preset cpu 200000, paper 160000")
    frames_per_batch: Optional[int] = cfg(None, "env steps per collector batch (per worker); preset cpu 50, paper 2")
    gamma: float = cfg(0.99, "discount")
    tau: Optional[float] = cfg(None, "target soft-update rate (drqv2 0.01, sac 0.005)")
    alpha_lr: float = cfg(1e-4, "sac: Adam learning rate of the learned temperature (PEBBLE's 0.0001, tuned for 1M "
                                "updates; the temperature moves about alpha_lr x updates in log)")
    init_alpha: float = cfg(0.1, "sac: the temperature's initial value (PEBBLE's 0.1)")
    alpha_end: Optional[float] = cfg(None, "sac: schedule the temperature instead of learning it: linear from "
                                           "--init-alpha to this value over the run (wide early, narrow late, as "
                                           "DrQ-v2's exploration std); unset: learned at --alpha-lr (PEBBLE's)")
    workers: int = cfg(1, "env processes (>1: TorchRL MultiSyncCollector)")
    camera: str = cfg("corner2", "Meta-World camera")
    sim_state: bool = cfg(False, "keep each step's simulator state in the replay (about 300 float64 numbers), so "
                                 "its segments can be rendered later without rendering every step (e.g. "
                                 "benchmarks/bench_segment_labels.py on a state-only run)")
    teacher_render: str = cfg("steps", "online, a teacher that watches the video (criticgpt, remote) of a SAC "
                                       "run with a state reward: steps (render every env step into the replay) | "
                                       "queries (keep each step's simulator state; render only the frames the "
                                       "teacher is shown of the pairs it is asked about, each once: the run "
                                       "renders no step). Other runs render what they need either way")
    policy_snapshots: bool = cfg(False, "sac: save the policy at every evaluation into OUT/policies (frame 0 "
                                        "included), for `rlaif collect --policy snapshots:DIR`: trajectories "
                                        "from every stage of training, as the seed paper collects its own")
    eval_video: bool = cfg(True, "write a video of the first episode of each evaluation")
    logger: str = cfg("csv", "csv | tensorboard | wandb")
    device: str = cfg("auto", "auto | cpu | cuda")
    threads: int = cfg(1, "torch CPU threads")
    channels_last: bool = cfg(True, "drqv2: NHWC encoder convolutions (measured faster, benchmarks/bench_drqv2.py)")
    compile: bool = cfg(False, "drqv2: torch.compile the encoder (see benchmarks/bench_drqv2.py)")
    progress: bool = cfg(True, "show a progress bar")
    # --- online preference feedback (--reward preference); frames are env frames, like --frames
    teacher: str = cfg("oracle", "online: who labels the segment pairs: oracle | criticgpt (--critic-run) | remote")
    critic_run: Optional[str] = cfg(None, "online, criticgpt: a `rlaif finetune` run directory")
    critic_checkpoint: str = cfg("frac_1", "online, criticgpt: which checkpoint of the run")
    critic_verdict: str = cfg("binary", "online, criticgpt: generate | scored | binary | direct (see "
                                                  "`rlaif train-reward`)")
    critic_swap: bool = cfg(False, "online, criticgpt: judge each pair in both orders and combine")
    endpoint: Optional[str] = cfg(None, "online, remote: base URL of an OpenAI-compatible server")
    remote_model: Optional[str] = cfg(None, "online, remote: served model name")
    mistake_rate: float = cfg(0.0, "online, oracle: B-Pref mistake probability")
    skip_threshold: float = cfg(0.0, "online, oracle: abstain when both segments fail below this progress")
    myopic_fraction: float = cfg(1.0, "online, oracle: judge only this last fraction of each segment")
    oracle_rule: str = cfg("dataset", "online, oracle: dataset (success, then its time, then late progress: the "
                                      "instruction dataset's rule) | return (PEBBLE's scripted teacher: the larger "
                                      "summed dense reward; --oracle-margin its tie margin)")
    oracle_margin: float = cfg(0.1, "online, oracle: the rule's tie margins (0.1: the dataset's rule, which calls "
                                    "most early-training segments comparable; 0: every differing pair decided, "
                                    "as PEBBLE's scripted teacher)")
    oracle_temperature: Optional[float] = cfg(None, "online, oracle, --oracle-rule return: give the probability "
                                                    "sigmoid((R1 - R0) / T) of the summed dense rewards as a soft "
                                                    "label instead of the verdict, so the fit recovers the dense "
                                                    "reward's shape, not only its order (1/T of its scale per step; "
                                                    "10 maps Meta-World's 0-10 into the tanh bound; measured to "
                                                    "teach worse than the verdicts on reach); unset: hard")
    unsup_frames: int = cfg(0, "PEBBLE's unsupervised pre-training: frames after the seed phase learnt from the "
                               "state-entropy reward, then the critic is reset (sac only)")
    feedback_start: Optional[int] = cfg(None, "online: frames before the first query (default: seed_frames + "
                                              "unsup_frames)")
    feedback_every: int = cfg(2000, "online: frames between queries (0: spread the budget's rounds evenly from "
                                    "the first query to the end of the run)")
    feedback_pairs: int = cfg(32, "online: pairs asked per query")
    feedback_window: Optional[int] = cfg(None, "online: draw the query candidates from the latest this many frames "
                                               "of the replay only (PEBBLE queries its last 100 episodes); unset: "
                                               "the whole replay")
    feedback_budget: int = cfg(256, "online: total labels")
    segment: int = cfg(25, "online: env steps per segment (PEBBLE: 50)")
    reward_input: str = cfg("pixels", "online: what the learnt reward reads: pixels (the rendered frame) | state "
                                      "(the 39-dim state reached) | state_action (it and the action, PEBBLE's); "
                                      "the teacher still judges what it judges (the critic: the video)")
    segment_stride: int = cfg(1, "online: env steps per segment frame the teacher and reward model see")
    selection: str = cfg("disagreement", "online: query selection: uniform | disagreement | entropy (B-Pref)")
    reward_epochs: int = cfg(20, "online: most passes over the labels per update (stops at --reward-accuracy)")
    reward_accuracy: float = cfg(0.97, "online: training accuracy that ends an update (PEBBLE: 0.97)")
    reward_fit_frames: Optional[int] = cfg(None, "online: train on windows of this many consecutive segment frames "
                                                 "(SURF's temporal crop; cheaper in proportion); unset: whole segments")
    reward_normalise: bool = cfg(False, "standardise a learnt reward (mean 0, std --reward-std): preference over the "
                                        "labelled steps, refitted each round, unless --reward-scale is set; "
                                        "reward_model / liv with the "
                                        "reward_norm saved beside them (over their training frames); env and "
                                        "sparse are never rescaled. Raw, learnt rewards were measured to vary "
                                        "10-3000x less than the dense reward (bench_reward_scale.py)")
    reward_hidden: int = cfg(256, "online, state inputs: hidden width of the reward MLP (PEBBLE: 256)")
    reward_depth: int = cfg(3, "online, state inputs: hidden layers of the reward MLP (PEBBLE: 3)")
    reward_lr: float = cfg(3e-4, "online: Adam learning rate of the reward model (PEBBLE: 0.0003)")
    reward_batch: int = cfg(32, "online: labelled pairs per reward-model step (PEBBLE: 128)")
    reward_std: float = cfg(1.0, "with --reward-normalise: the per-step standard deviation of the standardised "
                                 "learnt reward, online or saved (the scale SAC's temperature and learning rates "
                                 "meet; Meta-World's dense reward has 0.3-6 per env step, growing as the agent learns)")
    reward_scale: Optional[float] = cfg(None, "online: a fixed scale instead of the standardisation: the agent gets "
                                              "this times the ensemble's tanh-bounded mean reward (1: PEBBLE's; "
                                              "--reward-normalise then rescales reward_model / liv only)")
    heldout_pairs: int = cfg(128, "online: fresh replay pairs per round scored against the ground truth")
    teacher_batch: int = cfg(16, "online: pairs per teacher call (CriticGPT labels them in one batch)")

    def __post_init__(self) -> None:
        get_task(self.task)
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        if self.agent not in AGENTS:
            raise ValueError(f"agent must be one of {', '.join(AGENTS)}, got {self.agent!r}")
        if self.reward not in (*REWARDS, "preference"):
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}, preference; got {self.reward!r}")
        if self.reward == "reward_model" or (self.reward == "preference" and self.reward_model):
            if not self.reward_model:
                raise ValueError("--reward reward_model needs --reward-model DIR (the OUT/reward_model directory "
                                 "written by `rlaif train-reward`)")
            if not (Path(self.reward_model) / "model.json").exists():
                raise ValueError(f"--reward-model {self.reward_model}: no model.json there; pass the reward_model "
                                 f"directory written by `rlaif train-reward`")
        if self.reward == "liv":
            if not self.liv:
                raise ValueError("--reward liv needs --liv DIR (a compact LIV reward written by rlaif.reward.liv.save_liv; "
                                 "`rlaif compare-rewards` trains and saves one)")
            if not (Path(self.liv) / "liv.json").exists():
                raise ValueError(f"--liv {self.liv}: no liv.json there")
        if self.logger not in LOGGERS:
            raise ValueError(f"logger must be one of {', '.join(LOGGERS)}, got {self.logger!r}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.unsup_frames < 0:
            raise ValueError(f"unsup_frames must be >= 0, got {self.unsup_frames}")
        if self.unsup_frames and self.agent != "sac":
            raise ValueError("--unsup-frames (PEBBLE's state-entropy pre-training) needs --agent sac: the entropy "
                             "is estimated on the stored states, which the drqv2 replay does not keep")
        # --reward-normalise applies to the learnt rewards only (env_config, feedback_config): the preset may set it
        apply_preset(self, PRESETS)
        if self.teacher_render not in ("steps", "queries"):
            raise ValueError(f"teacher_render must be steps or queries, got {self.teacher_render!r}")
        if self.reward == "preference":
            self._check_feedback()
        # the settings recorded are the effective ones: where they do nothing, as nothing (so a run resumes under
        # a preset that sets them for the online critic rows)
        if not self.renders_queries:
            self.teacher_render = "steps"
        if self.reward != "preference":
            self.feedback_window = None
        self._check_reward_frames()
        if self.agent == "sac" and self.n_step != 1:
            self.n_step = 1  # TorchRL's SACLoss bootstraps one step
        if self.tau is None:
            self.tau = 0.01 if self.agent == "drqv2" else 0.005
        for k in ("alpha_lr", "init_alpha"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        if self.alpha_end is not None and not (self.agent == "sac" and 0 <= self.alpha_end <= self.init_alpha):
            raise ValueError(f"--alpha-end schedules SAC's temperature down from --init-alpha "
                             f"({self.init_alpha}): it needs --agent sac and 0 <= alpha_end <= init_alpha, got "
                             f"{self.alpha_end} with --agent {self.agent}")
        if self.policy_snapshots and self.agent != "sac":
            raise ValueError("--policy-snapshots saves a state policy (--agent sac): a DrQ-v2 policy reads frame "
                             "stacks, which `rlaif collect` does not render at every step")
        for k in ("frames", "image_size", "action_repeat", "batch_size", "update_every", "eval_every",
                  "eval_episodes", "frames_per_batch", "frame_stack", "n_step"):
            if getattr(self, k) < 1:
                raise ValueError(f"{k} must be >= 1, got {getattr(self, k)}")

    def _check_reward_frames(self) -> None:
        """A learned reward must see the frames it was trained on (size and camera), before any work starts."""
        from rlaif.reward.model import check_frames

        meta_file = {"reward_model": ("model.json", self.reward_model), "liv": ("liv.json", self.liv),
                     "preference": ("model.json", self.reward_model) if self.reward_model else None}.get(self.reward)
        if meta_file is None:
            return
        if self.reward_normalise and self.reward != "preference":
            saved_reward_norm(self.reward, meta_file[1])  # refused before any work when it has none
        frames = json.loads((Path(meta_file[1]) / meta_file[0]).read_text()).get("frames")
        check_frames(frames, image_size=self.image_size, camera=self.camera, source=f"--{self.reward.replace('_', '-')} "
                                                                                   f"{meta_file[1]}")

    def _check_feedback(self) -> None:
        from rlaif.reward import TEACHERS

        if self.teacher not in TEACHERS:
            raise ValueError(f"teacher must be one of {', '.join(TEACHERS)}, got {self.teacher!r}")
        if self.teacher == "criticgpt" and not (self.critic_run and (Path(self.critic_run) / "critic.json").exists()):
            raise ValueError(f"--teacher criticgpt needs --critic-run DIR, a `rlaif finetune` output directory "
                             f"(with critic.json); got {self.critic_run!r}")
        if self.teacher == "criticgpt":
            from rlaif.critic.checkpoint import check_critic_camera

            check_critic_camera(self.critic_run, self.camera, where="--camera")
        from rlaif.reward import ORACLE_RULES, REWARD_INPUTS

        if self.reward_input not in REWARD_INPUTS:
            raise ValueError(f"reward_input must be one of {', '.join(REWARD_INPUTS)}, got {self.reward_input!r}")
        if self.oracle_rule not in ORACLE_RULES:
            raise ValueError(f"oracle_rule must be one of {', '.join(ORACLE_RULES)}, got {self.oracle_rule!r}")
        if self.oracle_temperature is not None and (self.oracle_rule != "return" or self.teacher != "oracle"):
            raise ValueError("--oracle-temperature softens PEBBLE's segment-return teacher: it needs --teacher oracle "
                             f"--oracle-rule return (got --teacher {self.teacher} --oracle-rule {self.oracle_rule})")
        if self.oracle_temperature is not None and not self.oracle_temperature > 0:
            raise ValueError(f"--oracle-temperature must be > 0, got {self.oracle_temperature}")
        if self.feedback_every < 0:
            raise ValueError(f"feedback_every must be >= 0 (0: spread to the end of the run), got {self.feedback_every}")
        if self.feedback_window is not None and self.feedback_window // self.action_repeat < self.segment:
            raise ValueError(f"--feedback-window {self.feedback_window} frames holds less than one segment ({self.segment} "
                             f"env steps of {self.action_repeat} frames)")
        if self.reward_model:
            from rlaif.reward import check_reward_input

            check_reward_input(json.loads((Path(self.reward_model) / "model.json").read_text()), self.reward_input,
                               source=f"--reward-model {self.reward_model}")
        if self.teacher == "remote" and not (self.endpoint and self.remote_model):
            raise ValueError("--teacher remote needs --endpoint URL and --remote-model NAME")
        from rlaif.critic.backend import VERDICT_MODES

        if self.critic_verdict not in VERDICT_MODES:
            raise ValueError(f"critic_verdict must be one of {', '.join(VERDICT_MODES)}, got {self.critic_verdict!r}")
        self.feedback_config()  # validates the schedule before any work

    def feedback_config(self):
        """The online schedule in env steps (:class:`~rlaif.reward.FeedbackConfig`)."""
        from rlaif.reward import FeedbackConfig

        ar = self.action_repeat
        start = self.feedback_start if self.feedback_start is not None else self.seed_frames + self.unsup_frames
        every = self.feedback_every
        if every == 0:  # the rounds spread evenly over the rest of the run, the last one an interval before its end
            rounds = -(-self.feedback_budget // self.feedback_pairs)
            every = max(1, (self.frames - start) // rounds)
        return FeedbackConfig(first_query=start // ar, every=max(1, every // ar),
                              pairs_per_query=self.feedback_pairs, budget=self.feedback_budget, segment=self.segment,
                              frame_stride=self.segment_stride,
                              selection=self.selection, max_epochs=self.reward_epochs,
                              target_accuracy=self.reward_accuracy, heldout_pairs=self.heldout_pairs,
                              fit_frames=self.reward_fit_frames,
                              normalise=self.reward_normalise and self.reward_scale is None,
                              reward_std=self.reward_std,
                              reward_scale=1.0 if self.reward_scale is None else self.reward_scale, lr=self.reward_lr,
                              batch_size=self.reward_batch,
                              window=None if self.feedback_window is None else self.feedback_window // ar)

    # env steps, the unit of the collector
    @property
    def total_steps(self) -> int:
        return self.frames // self.action_repeat

    @property
    def teacher_frames(self) -> bool:
        """The online teacher watches the segments' video (the oracle reads the simulator's keys)."""
        return self.reward == "preference" and self.teacher != "oracle"

    @property
    def renders_queries(self) -> bool:
        """Only the frames a video teacher is shown are rendered, from the replay's simulator states
        (``--teacher-render queries`` where it applies: a SAC run whose learnt reward reads the state)."""
        return (self.teacher_render == "queries" and self.teacher_frames and self.reward_input != "pixels"
                and self.agent == "sac")

    @property
    def pixels_needed(self) -> bool:
        """The env renders: for a pixel agent, LIV, a pixel reward model, or an online teacher or reward that
        reads frames (a state reward taught by the oracle renders nothing)."""
        online_pixels = self.reward == "preference" and (
            self.reward_input == "pixels" or (self.teacher_frames and not self.renders_queries))
        offline_pixels = self.reward == "reward_model" and json.loads(
            (Path(self.reward_model) / "model.json").read_text())["config"].get("input", "pixels") == "pixels"
        return self.agent == "drqv2" or self.reward == "liv" or offline_pixels or online_pixels


# ------------------------------------------------------------------ wiring
def env_config(config: TrainPolicyConfig) -> PolicyEnvConfig:
    """The recipe's env settings as the library's :class:`~rlaif.agents.PolicyEnvConfig`."""
    path = config.reward_model if config.reward == "reward_model" else config.liv if config.reward == "liv" else None
    reward = "env" if config.reward == "preference" else config.reward  # preference: the replay is labelled, not the env
    return PolicyEnvConfig(config.task, reward=reward, reward_path=path, pixels=config.pixels_needed,
                           reward_normalise=config.reward_normalise and reward in ("reward_model", "liv"),
                           reward_std=config.reward_std,
                           image_size=config.image_size, action_repeat=config.action_repeat, camera=config.camera,
                           frame_stack=config.frame_stack if config.agent == "drqv2" else None,
                           sim_state=config.sim_state or config.renders_queries)


def _device(config: TrainPolicyConfig) -> torch.device:
    if config.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(config.device)


def agent_for(config: TrainPolicyConfig, action_spec, device: torch.device):
    """The recipe's agent, from its config (:func:`~rlaif.agents.make_agent`)."""
    return make_agent(config.agent, action_spec, device, frame_stack=config.frame_stack,
                      image_size=config.image_size, feature_dim=config.feature_dim, hidden_dim=config.hidden_dim,
                      lr=config.lr, tau=config.tau, gamma=config.gamma, std_steps=config.std_steps,
                      channels_last=config.channels_last, compile=config.compile, alpha_lr=config.alpha_lr,
                      init_alpha=config.init_alpha, alpha_end=config.alpha_end, alpha_steps=config.total_steps)


def replay_for(config: TrainPolicyConfig, scratch: Path):
    # never more rows than the run writes (its steps and one first row per episode): a checkpoint copies them all
    capacity = min(config.replay_capacity, config.total_steps + config.total_steps // 50 + 64 * config.workers)
    online = config.reward == "preference"
    return make_policy_replay(config.agent, capacity, streams=config.workers,
                              frame_stack=config.frame_stack, n_step=config.n_step, gamma=config.gamma,
                              scratch=scratch, frames=online and config.pixels_needed,
                              states=online and config.reward_input != "pixels",
                              sim_state=config.sim_state or config.renders_queries)


def make_feedback(config: TrainPolicyConfig, out: Path):
    """The online teacher loop (``--reward preference``), restored from ``OUT/feedback`` when a run resumes."""
    from rlaif.reward import OnlineFeedback, RewardModel, RewardModelConfig, load_reward_model, make_teacher
    labeller = make_teacher(config.teacher, task=config.task, cache=out / "feedback" / "labels.jsonl",
                            seed=config.seed, mistake_rate=config.mistake_rate, skip_threshold=config.skip_threshold,
                            myopic_fraction=config.myopic_fraction, oracle_margin=config.oracle_margin,
                            oracle_rule=config.oracle_rule, oracle_temperature=config.oracle_temperature,
                            pixels_key="pixels" if config.teacher_frames or
                            config.reward_input == "pixels" else "observation",
                            critic_run=config.critic_run,
                            critic_checkpoint=config.critic_checkpoint, critic_verdict=config.critic_verdict,
                            critic_swap=config.critic_swap, endpoint=config.endpoint,
                            remote_model=config.remote_model, batch_size=config.teacher_batch)
    torch.manual_seed(config.seed)
    if config.reward_model:
        model = load_reward_model(config.reward_model)
    elif config.reward_input == "pixels":
        model = RewardModel(RewardModelConfig(16, 128, 3))
    else:  # PEBBLE's reward MLP
        model = RewardModel(RewardModelConfig(hidden=config.reward_hidden, depth=config.reward_depth, ensemble_size=3,
                                              input=config.reward_input))
    frames = ({"image_size": config.image_size, "camera": config.camera, "frame_stride": config.segment_stride}
              if model.input == "pixels" else None)
    renderer = None
    if config.renders_queries:  # the teacher's frames, from the replay's simulator states
        from rlaif.envs import StateRenderer

        renderer = StateRenderer(config.task, camera=config.camera, image_size=config.image_size)
    feedback = OnlineFeedback(config.feedback_config(), labeller, out / "feedback", model=model, frames=frames,
                              seed=config.seed, env_reward_scale=1.0 / config.action_repeat, renderer=renderer)
    if feedback.load():
        print(f"online feedback resumed: {len(feedback.rounds)} rounds, {feedback.labels_used} labels")
    return feedback


# ---------------------------------------------------------------------- run
def run(config: TrainPolicyConfig) -> dict:
    torch.set_num_threads(config.threads)
    out = start_run(config, resumes="checkpoint")
    device = _device(config)
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    envs = env_config(config)
    probe = make_policy_env(envs, seed=config.seed, pixels=False, reward=False)
    action_spec = probe.action_spec
    probe.close()
    agent = agent_for(config, action_spec, device)
    replay = replay_for(config, out / "replay_scratch")
    logger = make_logger(config.logger, out / "logs", "train_policy",
                         run_name=f"train_policy-{config.task}-{config.reward}-{config.seed}")
    feedback = make_feedback(config, out) if config.reward == "preference" else None
    loop = LoopConfig(total_steps=config.total_steps, seed_steps=config.seed_frames // config.action_repeat,
                      eval_every_steps=max(1, config.eval_every // config.action_repeat),
                      update_every=config.update_every, batch_size=config.batch_size, workers=config.workers,
                      frames_per_batch=config.frames_per_batch, eval_episodes=config.eval_episodes,
                      final_eval_episodes=config.final_eval_episodes,
                      eval_video=config.eval_video, action_repeat=config.action_repeat, seed=config.seed,
                      unsup_steps=config.unsup_frames // config.action_repeat,
                      snapshot_meta={"task": get_task(config.task).name, "total_frames": config.frames,
                                     "action_repeat": config.action_repeat} if config.policy_snapshots else None,
                      progress=config.progress, label=f"{config.agent}/{config.reward}")
    counters = train_policy_loop(envs, agent, replay, out, loop, logger=logger, feedback=feedback, device=device,
                                 eval_pixels=config.agent == "drqv2")
    result = {
        "task": config.task, "agent": config.agent, "reward": config.reward, "seed": config.seed,
        "frames": counters["steps"] * config.action_repeat, "updates": counters["updates"],
        "replay_rows": len(replay), "episodes_started": counters["episodes_started"], "resumes": counters["resumes"],
        "final_success_rate": counters["evals"][-1]["success_rate"], "evals": counters["evals"],
        "seconds": counters.get("seconds", {}),
        "config": dataclasses.asdict(config),
    }
    if feedback is not None:
        feedback.save_final(out / "reward_model")
        result["feedback"] = {"teacher": feedback.labeller.backend.name, "labels": feedback.labels_used,
                              "rounds": feedback.rounds}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    print(f"{config.task} {config.agent}/{config.reward} seed {config.seed}: final success rate "
          f"{result['final_success_rate']:.2f} after {result['frames']} frames")
    return result


CONFIG = TrainPolicyConfig
"""What ``rlaif`` parses the command line into before calling :func:`run` (see ``recipes/cli.py``)."""
