"""``rlaif train-reward``: fit a pixel reward model to critic preferences (PEBBLE's loss, seed §3.3).

Steps: collect graded episodes of one task (unless ``--store`` is given) ->
split episodes into train / validation -> cut segment pairs -> label the
training pairs with the critic (``oracle`` by default: the dataset's
ground-truth rule with optional B-Pref noise; ``criticgpt``: a fine-tuned
critic from ``rlaif finetune``; ``remote``: an OpenAI-compatible endpoint) through the label cache -> train the ensemble with
:class:`~rlaif.reward.PreferenceLoss` -> report agreement with the ground-truth
rule on held-out pairs. Writes ``OUT/reward_model/`` (safetensors + json),
``OUT/labels.jsonl``, ``OUT/metrics.json``, ``OUT/reward_quality.{json,png}``
(Figure 5 on the validation episodes: dense, sparse, a compact LIV trained
here on the same episodes, and the learned reward: normalised returns,
success AUC, pairwise agreement), ``OUT/liv/`` (that compact LIV with the
task's text goal, for ``rlaif train-policy --reward liv``) and TorchRL CSV logs; a killed run
resumes from its last complete epoch checkpoint (``OUT/checkpoint/epoch_XXXX/``).
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import rlaif  # noqa: F401  (headless GL backend before torchrl imports mujoco)
import torch
from tqdm.auto import tqdm

from rlaif_recipes._config import InputError, cfg, require_dir, start_run
from rlaif.collect import RecordingSettings, TrajectoryStore, collect_episodes, plan_episodes
from rlaif.envs import get_task
from rlaif.reward import RewardModel, RewardModelConfig, fit_reward_norm, save_reward_model
from rlaif.reward.labeller import CriticLabeller, OracleBackend, make_teacher
from rlaif.reward.liv import LIVReward, save_liv, train_liv
from rlaif.reward.pairs import frames_with_info, sample_segment_pairs
from rlaif.reward.quality import reward_quality, write_reward_quality
from rlaif.reward.training import (
    agreement, label_agreement, preference_epoch, resume_reward_checkpoint, save_reward_checkpoint,
)
from rlaif.utils.logging import make_logger


@dataclass
class TrainRewardConfig:
    """Train a pixel reward model from critic preferences on one task."""

    PRESET_STAGE: ClassVar[str] = "train-reward"
    """``--preset P`` at the command line: the defaults are ``rlaif pipeline --preset P``'s train-reward settings."""

    out: str = cfg("runs/reward", "output directory")
    task: str = cfg("reach", "Meta-World task")
    store: Optional[str] = cfg(None, "trajectory store; default OUT/trajectories, collected if missing")
    seed: int = cfg(0, "seed of collection, splits, pairs and initialisation")
    episodes: int = cfg(24, "episodes collected for the task")
    qualities: tuple[float, ...] = cfg((0.0, 0.25, 0.5, 0.75, 1.0), "policy quality levels of the collection")
    image_size: int = cfg(64, "frame side; train the policy's env at the same size")
    camera: Optional[str] = cfg(None, "Meta-World camera of the collected episodes (default: the critic run's with "
                                      "--critic criticgpt, else corner2); train the policy's env with the same")
    store_frame_stride: int = cfg(5, "frames kept every k steps when collecting")
    workers: int = cfg(2, "collection processes")
    val_fraction: float = cfg(0.25, "share of episodes held out for validation pairs")
    segment_frames: int = cfg(10, "frames per segment (x the store's stride = steps)")
    train_pairs: int = cfg(600, "labelled training pairs")
    val_pairs: int = cfg(200, "validation pairs (scored against the ground-truth rule)")
    critic: str = cfg("oracle", "'oracle', 'criticgpt' (--critic-run) or 'remote' (--endpoint)")
    critic_run: Optional[str] = cfg(None, "criticgpt: a `rlaif finetune` run directory")
    critic_checkpoint: str = cfg("frac_1", "criticgpt: which checkpoint of the run (frac_0.125 ... frac_1)")
    critic_device: str = cfg("cpu", "criticgpt: device the critic labels on (cpu or cuda)")
    critic_verdict: str = cfg("generate", "criticgpt: 'generate' (parsed from the reply; unparsable = abstain), "
                                          "'scored' (likeliest Answer 0/1/2 after the reply), 'binary' (1 vs 2) or "
                                          "'direct' (1 vs 2 after the binary judgement prompt, nothing generated)")
    critic_swap: bool = cfg(False, "criticgpt: judge each pair in both orders and combine (cancels position "
                                   "bias; twice the labelling cost)")
    mistake_rate: float = cfg(0.0, "oracle: B-Pref mistake probability")
    skip_threshold: float = cfg(0.0, "oracle: abstain when both segments fail below this progress")
    myopic_fraction: float = cfg(1.0, "oracle: judge only this last fraction of each segment")
    endpoint: Optional[str] = cfg(None, "remote: base URL of an OpenAI-compatible server, e.g. http://host:8000/v1")
    remote_model: Optional[str] = cfg(None, "remote: served model name")
    ensemble_size: int = cfg(3, "reward-model ensemble members (PEBBLE: 3)")
    channels: int = cfg(16, "conv width")
    hidden: int = cfg(128, "MLP width")
    epochs: int = cfg(6, "passes over the training pairs")
    batch_size: int = cfg(64, "pairs per update")
    lr: float = cfg(3e-4, "Adam learning rate")
    liv_steps: int = cfg(300, "steps of the compact LIV baseline trained on the same episodes (0: no LIV)")
    progress: bool = cfg(True, "show progress bars")

    def __post_init__(self) -> None:
        get_task(self.task)
        if self.critic not in ("oracle", "criticgpt", "remote"):
            raise ValueError(f"critic must be 'oracle', 'criticgpt' or 'remote', got {self.critic!r}")
        if self.critic == "criticgpt" and not self.critic_run:
            raise ValueError("--critic criticgpt needs --critic-run DIR (a `rlaif finetune` output directory)")
        from rlaif.critic.backend import VERDICT_MODES

        if self.critic_verdict not in VERDICT_MODES:
            raise ValueError(f"critic_verdict must be one of {', '.join(VERDICT_MODES)}, got {self.critic_verdict!r}")
        if self.critic == "remote" and not (self.endpoint and self.remote_model):
            raise ValueError("--critic remote needs --endpoint and --remote-model")
        if self.camera is not None:
            from rlaif.envs.metaworld import check_camera

            check_camera(self.camera)
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction}")


def _episodes(config: TrainRewardConfig, out: Path):
    store_root = Path(config.store) if config.store else out / "trajectories"
    if not config.store:
        specs = plan_episodes([config.task], config.episodes, config.qualities, config.seed)
        settings = RecordingSettings(config.camera, config.image_size, config.store_frame_stride, 1)
        collect_episodes(str(store_root), specs, settings=settings, workers=config.workers, progress=config.progress)
    store = TrajectoryStore(store_root)
    ids = sorted(m.episode_id for m in store.metas() if m.task == get_task(config.task).name)
    if len(ids) < 4:
        raise ValueError(f"the store at {store_root} has {len(ids)} episodes of {config.task!r}; need at least 4")
    random.Random(config.seed).shuffle(ids)
    n_val = max(2, int(round(config.val_fraction * len(ids))))
    load = [frames_with_info(store.load(i)) for i in ids]
    return load[n_val:], load[:n_val]


def _labeller(config: TrainRewardConfig, out: Path) -> CriticLabeller:
    return make_teacher(config.critic, task=config.task, cache=out / "labels.jsonl", seed=config.seed,
                        mistake_rate=config.mistake_rate, skip_threshold=config.skip_threshold,
                        myopic_fraction=config.myopic_fraction, critic_run=config.critic_run,
                        critic_checkpoint=config.critic_checkpoint, critic_device=config.critic_device,
                        critic_verdict=config.critic_verdict, critic_swap=config.critic_swap,
                        endpoint=config.endpoint, remote_model=config.remote_model)


def _reward_quality(config: TrainRewardConfig, model: RewardModel, train_eps, val_eps, val_pairs, out: Path) -> dict:
    """Figure 5 on the validation episodes: the env's dense reward, sparse success, LIV, and this model."""
    def model_reward(frames):
        return model.members(frames["pixels"]).mean(0).squeeze(-1)

    rewards = {
        "env dense": lambda f: f["next", "env_reward"].squeeze(-1),
        "sparse (trivial)": lambda f: f["next", "success"].squeeze(-1).float(),
    }
    if config.liv_steps > 0:
        goal = get_task(config.task).goal
        encoder, text = train_liv(train_eps, [goal] * len(train_eps), steps=config.liv_steps, seed=config.seed)
        liv_text = LIVReward.from_text(encoder, text, goal)
        norm = fit_reward_norm(liv_text.rewards, torch.cat([ep["pixels"] for ep in train_eps]), seed=config.seed)
        save_liv(out / "liv", liv_text, extra={"task": config.task, "goal_text": goal, "episodes": len(train_eps),
                                               "frames": frames_contract(config), "reward_norm": norm})
        finals = torch.stack([ep["pixels"][-1] for ep in train_eps if bool(ep["next", "success"].any())])
        liv_image = LIVReward.from_goal_frames(encoder, finals)
        rewards["LIV compact (text goal)"] = lambda f: liv_text.rewards(f["pixels"])
        rewards["LIV compact (goal frames)"] = lambda f: liv_image.rewards(f["pixels"])
    rewards[f"reward model ({config.critic})"] = model_reward
    successes = [bool(ep["next", "success"].any()) for ep in val_eps]
    result = reward_quality(val_eps, successes, rewards, val_pairs)
    write_reward_quality(result, out, title=f"{config.task}: {len(val_eps)} held-out episodes")
    return result


def frames_contract(config) -> dict:
    """The frames the reward is trained on, its store's (saved with it; other frames are refused where it is
    used)."""
    settings = TrajectoryStore(Path(config.store) if config.store else Path(config.out) / "trajectories").settings
    return {"image_size": int(settings["image_size"][0]), "camera": settings["camera"],
            "frame_stride": int(settings["frame_stride"])}


def run(config: TrainRewardConfig) -> dict:
    require_dir("--store", config.store, "store.json", "pass a trajectory store (`rlaif collect --out OUT` writes "
                                                       "OUT/store), or leave --store out to collect here")
    if config.critic == "criticgpt":
        require_dir("--critic-run", config.critic_run, "critic.json", "pass a `rlaif finetune` output directory")
    if config.critic == "criticgpt":
        from rlaif.critic.checkpoint import check_critic_camera, critic_camera

        config.camera = config.camera or critic_camera(config.critic_run)  # the critic's view by default
        try:
            if config.store:
                check_critic_camera(config.critic_run, TrajectoryStore(config.store).settings["camera"],
                                    where="the camera of --store")
            else:
                check_critic_camera(config.critic_run, config.camera, where="--camera")
        except ValueError as exc:
            raise InputError(str(exc)) from exc
    config.camera = config.camera or "corner2"
    out = start_run(config, resumes="checkpoint")
    train_eps, val_eps = _episodes(config, out)
    train = sample_segment_pairs(train_eps, config.train_pairs, config.segment_frames, random.Random(config.seed))
    val = sample_segment_pairs(val_eps, config.val_pairs, config.segment_frames, random.Random(config.seed + 1))

    truth = CriticLabeller(OracleBackend())  # noiseless ground truth, never cached
    val_truth = truth(val.clone())["preference"]
    train_truth = truth(train.clone())["preference"]
    labelled = _labeller(config, out)(train)
    kept = ~labelled["abstained"]
    if not bool(kept.any()):
        raise SystemExit(f"the critic ({labelled['critic']}) abstained on all {len(kept)} training pairs: nothing to "
                         "train on. Check it with `rlaif evaluate-critic`, or read its verdicts by likelihood with "
                         "--critic-verdict scored")
    labels = label_agreement(labelled["preference"], labelled["abstained"], train_truth)
    data = labelled.select(("segment_0", "pixels"), ("segment_1", "pixels"), "preference")[kept]

    torch.manual_seed(config.seed)
    model = RewardModel(RewardModelConfig(config.channels, config.hidden, config.ensemble_size))
    optim = torch.optim.Adam(model.trainable_parameters(), lr=config.lr)
    ckpt = out / "checkpoint"
    start_epoch, history = resume_reward_checkpoint(ckpt, model, optim)
    logger = make_logger("csv", out / "logs", "train_reward")
    for epoch in tqdm(range(start_epoch, config.epochs), desc="train-reward", unit="epoch",
                      initial=start_epoch, total=config.epochs, disable=not config.progress):
        fit = preference_epoch(model, optim, data, batch_size=config.batch_size,
                               generator=torch.Generator().manual_seed(config.seed * 1000 + epoch))
        row = {"epoch": epoch, "loss": fit["loss"], "train_label_accuracy": fit["accuracy"],
               "val_agreement": agreement(model, val, val_truth)}
        history.append(row)
        for k, v in row.items():
            if k != "epoch":
                logger.log_scalar(k, v, step=epoch)
        save_reward_checkpoint(ckpt, epoch, model, optim, history)
    # the standardisation --reward-normalise applies: the reward's mean and std over the training episodes' frames
    norm = fit_reward_norm(model.predict, torch.cat([ep["pixels"] for ep in train_eps]), seed=config.seed)
    save_reward_model(out / "reward_model", model, extra={"task": config.task, "critic": labelled["critic"],
                                                          "reward_norm": norm}, frames=frames_contract(config))
    quality = _reward_quality(config, model, train_eps, val_eps, val, out)
    metrics = {
        "task": config.task,
        "critic": labelled["critic"],
        "train_pairs": config.train_pairs,
        "abstained": int(labelled["abstained"].sum()),
        "label_agreement_with_ground_truth": labels["agreement"],
        "label_agreement_where_both_decide": labels["agreement_where_both_decide"],
        "label_ties_on_decided_pairs": labels["ties_on_decided"],
        "decided_pairs": labels["decided"],
        "val_episodes": len(val_eps),
        "final_val_agreement": history[-1]["val_agreement"] if history else None,
        "reward_quality": {k: {m: v[m] for m in ("auc_success", "pairwise_agreement")} for k, v in quality.items()},
        "history": history,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(f"reward model at {out / 'reward_model'}: validation agreement with the ground truth "
          f"{metrics['final_val_agreement']:.3f}")
    return metrics


CONFIG = TrainRewardConfig
"""What ``rlaif`` parses the command line into before calling :func:`run` (see ``recipes/cli.py``)."""
