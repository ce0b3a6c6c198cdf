"""``rlaif pipeline``: the seed paper end to end in one run directory, resumable stage by stage.

Stages, in order (each is also a command of its own, and ``--stages NAME``
runs one inside the run directory):

==================  =====================================================  ===============
stage               what it does                                           writes
==================  =====================================================  ===============
``dataset``         collect graded trajectories, build the instruction     ``RUN/dataset``
                    dataset (``rlaif dataset``)
``finetune``        fine-tune CriticGPT (``rlaif finetune``)               ``RUN/critic``
``evaluate-critic`` Table 1 (``rlaif evaluate-critic``)                    ``RUN/table1``
``train-reward``    label segment pairs with the critic, train the reward  ``RUN/reward/TASK``
                    model, Figure 5 (``rlaif train-reward``)
``compare-rewards`` policies with the dense (baseline), sparse and         ``RUN/policy``
                    critic-taught rewards, Figures 3-4 (``rlaif compare-rewards``)
``report``          one HTML + markdown report (``rlaif report``)          ``RUN/report``
==================  =====================================================  ===============

``RUN/manifest.json`` records the pipeline's config, package versions, the
git commit, seeds, and per stage: its full config, the content hashes
(sha256) of its inputs (the outputs of the stages it reads) and of its
outputs, and its timing. On a rerun a stage is skipped when it is *fresh*:
done, same config, same input hashes, outputs unchanged on disk. Otherwise it
runs: a stage that was interrupted with the same settings resumes from its own
checkpoints; a stage whose settings or inputs changed, or whose outputs were
altered, starts again from an empty directory. ``--dry-run`` prints each
stage's state and why.

Presets (``--overrides STAGE.FIELD=VALUE`` changes any stage field; every stage command takes the same
``--preset``, ``rlaif finetune --preset smoke``, and then defaults to that preset's settings for its stage,
:func:`command_defaults`; ``rlaif train-policy`` to those of the compare-rewards stage's policy runs):

* ``cpu``: 2 CPU cores, under 60 minutes of stage time on idle cores
  (``benchmarks/results/pipeline_cpu/manifest.json``): the dataset's cpu preset, the compact critic, the reward
  model on ``reach`` (a task the critic never saw), and SAC on state for 2 seeds x 16K frames with the dense
  reward, sparse success and the reward learnt online from the critic's labels.
* ``paper``: the seed paper's scale on a GPU: LLaVA-1.5-7B from
  ``--llava-dir`` (LoRA r128), 16 + 5 tasks with 1.5K pairs per task, DrQ-v2
  for 300K frames x 3 seeds on four test tasks. Refuses to start without the
  weights directory or a CUDA GPU.
* ``smoke``: tiny everything, a few minutes; checks that the chain runs, its
  numbers mean nothing.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import rlaif  # noqa: F401  (headless GL backend before torchrl imports mujoco)
from rlaif_recipes._config import cfg, config_to_dict
from rlaif.pipeline import (
    Manifest, Stage, join_overrides, launch_torchrun, run_stages, settings_defaults, settings_without, stage_state,
    tree_digest,
)
from rlaif.pipeline import parse_overrides as _parse_overrides

__all__ = ["PipelineConfig", "STAGES", "PRESETS", "DEFAULT_PRESET", "run", "tree_digest", "stage_states",
           "parse_overrides", "stage_fields", "command_defaults"]


STAGES: tuple[Stage, ...] = (
    Stage("dataset", "rlaif_recipes.dataset", "dataset", (), ("dataset.json", "card.md"),
          "collect graded trajectories and build the instruction dataset"),
    Stage("finetune", "rlaif_recipes.finetune", "critic", ("dataset",), ("critic.json", "checkpoints/frac_1"),
          "fine-tune CriticGPT (frozen encoder + LM, LoRA + projector)"),
    Stage("evaluate-critic", "rlaif_recipes.evaluate_critic", "table1", ("dataset", "finetune"),
          ("table1.json", "table1_binary.json", "table1_direct.json", "diagnostics.json"),
          "Table 1: the critic's accuracy per split, and the diagnostics of where it fails"),
    Stage("train-reward", "rlaif_recipes.train_reward", "reward", ("dataset", "finetune"),
          ("{task}/reward_model/model.json", "{task}/liv/liv.json", "{task}/reward_quality.json"),
          "label segment pairs with the critic, train the reward model (PEBBLE loss), Figure 5"),
    Stage("compare-rewards", "rlaif_recipes.compare_rewards", "policy", ("finetune", "train-reward"),
          ("results.json", "success_curves.png"),
          "train policies with the dense, sparse and critic-taught rewards, Figures 3-4"),
    Stage("report", "rlaif_recipes.report", "report", ("dataset", "evaluate-critic", "train-reward", "compare-rewards"),
          ("report.html", "report.md"), "write the HTML + markdown report"),
)
_BY_NAME = {s.name: s for s in STAGES}
# Fields that change how a stage runs, not what it produces: not compared for staleness.
_FREE_FIELDS = {"progress", "threads"}

DEFAULT_PRESET = "cpu"
"""The preset of ``rlaif pipeline`` and of every stage command (``rlaif finetune --preset``) when none is given."""

PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {
        "tasks": ("reach",), "seeds": (0, 1),
        "dataset": {"preset": "cpu"},
        # the design selected on held-out episodes of training tasks: an LM pretrained on frame transcripts, one
        # token per frame, stage 1 aligned to the transcript's embeddings;
        # vision pretraining stopped at 500 steps, selected on held-out training tasks (2026-12-15: the binary
        # verdict 0.78 against 0.63 on button-press-topdown + push, at a cost on the 14 training tasks' own episodes);
        # every non-tie pair also trained as a binary judgement, and the vision loss weighting positions, selected
        # on the 12 + 4 split (2026-12-17, 2 seeds, the same backbones: the verdict right after the binary prompt,
        # both orders, 0.829 / 0.761 on the held-out tasks against 0.709 / 0.707 after the analysis; the positions
        # weighting alone had tied the earlier preset's rule weighting with centred targets);
        # the vision targets centred per task, with the positions weighting (2026-12-18, 2 seeds: held-out tasks
        # both orders 0.822 / 0.817 against 0.829 / 0.761 uncentred, the mean +0.025 and the seed spread 0.005
        # against 0.068; plate-slide-side 0.917 / 0.873 against 0.892 / 0.930)
        "finetune": {"vision_steps": 500, "vision_weighting": "positions", "vision_centre": True,
                     "lm_steps": 400, "mm_steps": 500,
                     "epochs": 4.0, "tokens_per_frame": 1, "lm_transcript": True, "mm_align": 1.0,
                     "binary_share": 1.0},
        # every non-tie pair of every column but Train (400 of its ~3,600)
        "evaluate-critic": {"fractions": (1.0,), "max_pairs": None, "train_max_pairs": 400},
        "train-reward": {"episodes": 30, "image_size": 64, "segment_frames": 50, "train_pairs": 200,
                         # the critic's labels: the verdict after the binary judgement prompt (one forward pass
                         # per order, nothing generated; the reading the 12 + 4 split selected)
                         "val_pairs": 100, "epochs": 4, "workers": 2, "critic_verdict": "direct",
                         # the compact critic prefers the second trajectory shown: judge both orders (measured:
                         # held-out pair agreement of the reward model 0.11 without, 0.77 with)
                         "critic_swap": True},
        # the dense reward as the baseline, sparse success, and the reward learnt online from the critic's labels on
        # the agent's own segments with the design the policy comparison adopted on training tasks
        # (docs/experiments/online-preference.md E62, benchmarks/online_preference.sh): a 2 x 64 state reward MLP
        # (the critic still watches the video), segments of 25 env steps, 128 pairs a round spread to the end of
        # the run (the first round uniform) from the latest 5,000 frames, PEBBLE's tanh-bounded scale, each
        # refit over every label until 97% training accuracy or 50 passes; E62's label density (2,048 labels per
        # 60K frames) at the 16K frames that fit the preset's 60 minutes; the run renders no step, only the frames
        # the critic is shown of the pairs it is asked about (from the replay's simulator states, E66); two runs at
        # a time. The compact LIV and the critic's offline reward model (pixel rewards, which render every step)
        # are measured in the policy comparison beside the oracle's row (E62, E64), their quality in train-reward.
        "compare-rewards": {"preset": "cpu", "frames": 16_000, "seed_frames": 2000, "eval_every": 2000,
                            "eval_episodes": 5, "final_eval_episodes": 50,
                            "rewards": ("env", "sparse", "preference"),
                            "online_teachers": ("criticgpt",), "reward_input": "state", "teacher_render": "queries",
                            "oracle_rule": "return", "oracle_margin": 0.0,  # the oracle's, when a row adds it
                            "segment": 25, "segment_stride": 1, "feedback_every": 0, "feedback_pairs": 128,
                            "feedback_budget": 512, "online_feedback_window": 5000,
                            "critic_verdict": "direct", "online_epochs": 50,
                            "online_fit_frames": None, "reward_hidden": 64, "reward_depth": 2, "reward_lr": 3e-3,
                            "reward_batch": 64, "reward_normalise": True, "reward_std": 5.0, "online_reward_scale": 1.0,
                            "workers": 2},
        "report": {},
    },
    "paper": {
        # the tasks the seed paper's text names among Figure 3's (all four unseen in fine-tuning)
        "tasks": ("reach", "button-press-wall", "reach-wall", "coffee-button"), "seeds": (0, 1, 2),
        "dataset": {"preset": "paper"},
        # LLaVA-1.5's LoRA recipe (lr 2e-4, projector 2e-5, r128/alpha256, 1 epoch); 36 pooled tokens per frame
        # keep 2 x 8 frames within Vicuna's 4K context
        "finetune": {"backbone": "llava", "device": "cuda", "dtype": "bfloat16", "batch_size": 32, "micro_batch": 4,
                     "epochs": 1.0, "lr": 2e-4, "projector_lr": 2e-5, "lora_rank": 128, "lora_alpha": 256.0,
                     "tokens_per_frame": 36},
        "evaluate-critic": {"device": "cuda", "max_pairs": 500, "train_max_pairs": 500},
        "train-reward": {"episodes": 100, "image_size": 84, "segment_frames": 50, "train_pairs": 2000,
                         "val_pairs": 500, "epochs": 10, "workers": 8, "critic_device": "cuda"},
        "compare-rewards": {"preset": "paper", "device": "cuda", "eval_episodes": 10},
        "report": {},
    },
    "smoke": {
        "tasks": ("reach",), "seeds": (0,),
        "dataset": {"preset": "cpu", "train_tasks": ("plate-slide-side", "button-press"), "test_tasks": ("reach",),
                    "per_task_sets": ("plate-slide-side",), "episodes_per_task": 4, "image_size": 32,
                    "segment_length": 200, "frame_stride": 20, "num_frames": 3, "pairs_per_task": 8,
                    "test_pairs_per_task": 8, "hard_pairs_per_task": 4, "write_videos": False},
        "finetune": {"vision_steps": 3, "lm_steps": 3, "mm_steps": 3, "vocab_size": 400, "lm_dim": 32,
                     "lm_layers": 1, "lm_heads": 2, "lm_ffn": 64, "vision_dim": 16, "vision_channels": 8,
                     "batch_size": 4, "micro_batch": 2, "lora_rank": 2, "tokens_per_frame": 1, "epochs": 1.0,
                     "vision_weighting": "positions", "binary_share": 1.0, "threads": 1},
        "evaluate-critic": {"fractions": (1.0,), "max_pairs": 4, "train_max_pairs": 4, "max_new_tokens": 16,
                            "diagnostic_pairs": 4},
        "train-reward": {"episodes": 5, "image_size": 32, "segment_frames": 5, "train_pairs": 12, "val_pairs": 8,
                         "epochs": 1, "ensemble_size": 2, "channels": 8, "hidden": 16, "batch_size": 8,
                         "liv_steps": 3, "workers": 1, "critic_verdict": "direct", "critic_swap": True},
        "compare-rewards": {"preset": "cpu", "frames": 100, "seed_frames": 50, "eval_every": 100,
                            "eval_episodes": 1, "hidden_dim": 16, "batch_size": 8},
        "report": {},
    },
}


@dataclass
class PipelineConfig:
    """Run the seed paper's pipeline end to end into one run directory (resumable stage by stage)."""

    out: str = cfg("runs/pipeline", "run directory; every stage writes below it, manifest.json describes it")
    preset: str = cfg(DEFAULT_PRESET, "cpu (2 CPU cores, ~57 min of stage time on idle cores) | paper (GPU, LLaVA-1.5-7B, 300K-frame DrQ-v2) | "
                             "smoke (minutes; checks the chain, numbers mean nothing)")
    stages: tuple[str, ...] = cfg((), "run only these stages (the stages they read must be done); default: all, "
                                      "each skipped while fresh")
    force: tuple[str, ...] = cfg((), "rerun these stages even when fresh (what reads them follows if their "
                                     "outputs change)")
    tasks: Optional[tuple[str, ...]] = cfg(None, "reward-model and policy tasks; preset cpu reach, paper "
                                                 "reach,button-press-wall,reach-wall,coffee-button")
    seeds: Optional[tuple[int, ...]] = cfg(None, "policy seeds; preset cpu 0,1, paper 0,1,2")
    seed: int = cfg(0, "seed of the dataset, the critic and the reward model")
    llava_dir: Optional[str] = cfg(None, "paper: local llava-hf LLaVA-1.5-7B directory (its zero-shot row joins "
                                         "Table 1)")
    finetune_procs: int = cfg(1, "processes of the finetune stage; >1 launches it under torchrun (DDP: gloo on "
                                 "CPU, nccl on GPUs)")
    overrides: tuple[str, ...] = cfg((), "stage fields, STAGE.FIELD=VALUE[,...], e.g. "
                                         "finetune.epochs=8,compare-rewards.frames=20000")
    dry_run: bool = cfg(False, "print each stage's state (fresh, or why it would run) and exit")
    progress: bool = cfg(True, "progress bars")

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose one of {', '.join(PRESETS)}")
        for name in tuple(self.stages) + tuple(self.force):
            if name not in _BY_NAME:
                raise ValueError(f"unknown stage {name!r}; stages: {', '.join(_BY_NAME)}")
        if self.tasks is None:
            self.tasks = PRESETS[self.preset]["tasks"]
        if self.seeds is None:
            self.seeds = PRESETS[self.preset]["seeds"]
        if not self.tasks or not self.seeds:
            raise ValueError("--tasks and --seeds must name at least one task and seed")
        if self.preset == "paper" and not self.llava_dir:
            raise ValueError("--preset paper needs --llava-dir DIR: a local llava-hf LLaVA-1.5-7B checkpoint "
                             "(`hf download llava-hf/llava-1.5-7b-hf --local-dir DIR` on a machine "
                             "with network access)")
        if self.finetune_procs < 1:
            raise ValueError(f"finetune_procs must be >= 1, got {self.finetune_procs}")
        self.overrides = tuple(join_overrides(self.overrides))
        parse_overrides(self.overrides)  # fail now, at the command line, on a bad entry
        for stage in STAGES:  # and on a bad value: every stage's config checks its fields before any stage runs
            try:
                stage_configs(self, Path(self.out), stage)
            except (ValueError, FileNotFoundError) as exc:
                raise ValueError(f"the {stage.name} stage's settings (--preset {self.preset}"
                                 + (f", --overrides {','.join(self.overrides)}" if self.overrides else "")
                                 + f"): {exc}") from None


CONFIG = PipelineConfig


# ------------------------------------------------------------------ overrides
# fields the pipeline sets itself: where a stage reads and writes
_OWNED = {
    "dataset": {"out", "store", "seed"},
    "finetune": {"out", "dataset", "seed", "llava_dir"},
    "evaluate-critic": {"out", "runs", "dataset", "llava_dir"},
    "train-reward": {"out", "task", "seed", "critic", "critic_run"},
    "compare-rewards": {"out", "tasks", "seeds", "reward_models", "liv", "critic_run"},
    "report": {"run", "out"},
}


def parse_overrides(items) -> dict[str, dict[str, Any]]:
    """``STAGE.FIELD=VALUE`` strings -> ``{stage: {field: typed value}}``, checked against the stage configs."""
    return _parse_overrides(items, _BY_NAME, _OWNED)


# ------------------------------------------------------------------ stage configs
def _default(stage: str, name: str) -> Any:
    """A stage config's dataclass default of field ``name``."""
    cls = importlib.import_module(_BY_NAME[stage].module).CONFIG
    return next(f.default for f in dataclasses.fields(cls) if f.name == name)


def stage_fields(preset: str, stage: str, overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """The fields ``preset`` (and ``overrides``, :func:`parse_overrides`) set on ``stage``'s config, but for where
    it reads and writes, which the pipeline sets itself (``_OWNED``)."""
    overrides = overrides or {}
    fields = {**PRESETS[preset][stage], **overrides.get(stage, {})}
    if stage == "compare-rewards":
        fields.setdefault("rewards", ("sparse", "liv", "reward_model"))
        # policies see the frames the rewards were trained on (the rewards refuse others)
        fields.setdefault("image_size", stage_fields(preset, "train-reward", overrides).get(
            "image_size", _default("train-reward", "image_size")))
    return fields


# train-policy is no stage: its preset is what the compare-rewards stage gives its policy runs
# (rlaif_recipes.compare_rewards.run): compare-rewards field -> train-policy field
_POLICY_FIELDS = {
    "preset": "preset", "agent": "agent", "frames": "frames", "seed_frames": "seed_frames",
    "eval_every": "eval_every", "eval_episodes": "eval_episodes", "final_eval_episodes": "final_eval_episodes",
    "image_size": "image_size", "hidden_dim": "hidden_dim", "batch_size": "batch_size",
    "action_repeat": "action_repeat", "alpha_lr": "alpha_lr", "init_alpha": "init_alpha", "device": "device",
    "reward_normalise": "reward_normalise", "reward_std": "reward_std", "online_reward_scale": "reward_scale",
    # the online (preference) rows' schedule, reward model and teachers
    "feedback_every": "feedback_every", "feedback_pairs": "feedback_pairs", "feedback_budget": "feedback_budget",
    "segment": "segment", "segment_stride": "segment_stride", "unsup_frames": "unsup_frames",
    "online_epochs": "reward_epochs", "online_fit_frames": "reward_fit_frames", "reward_input": "reward_input",
    "reward_hidden": "reward_hidden", "reward_depth": "reward_depth", "reward_lr": "reward_lr",
    "reward_batch": "reward_batch",
    "critic_verdict": "critic_verdict", "critic_swap": "critic_swap", "oracle_margin": "oracle_margin",
    "oracle_rule": "oracle_rule", "online_feedback_window": "feedback_window", "teacher_render": "teacher_render",
}


def command_defaults(preset: str, command: str) -> dict[str, Any]:
    """What ``rlaif COMMAND --preset PRESET`` defaults to: the preset's settings for that stage
    (:func:`stage_fields`), for compare-rewards also its tasks and seeds, for train-policy those of the
    compare-rewards stage's policy runs."""
    if command == "train-policy":
        from types import SimpleNamespace

        from rlaif_recipes import compare_rewards
        from rlaif_recipes._config import apply_preset

        cmp = SimpleNamespace(**{f.name: f.default for f in dataclasses.fields(compare_rewards.CONFIG)})
        vars(cmp).update(stage_fields(preset, "compare-rewards"))
        apply_preset(cmp, compare_rewards.PRESETS)  # as CompareRewardsConfig does
        return {ours: getattr(cmp, theirs) for theirs, ours in _POLICY_FIELDS.items()}
    fields = stage_fields(preset, command)
    if command == "compare-rewards":
        fields.update(tasks=PRESETS[preset]["tasks"], seeds=PRESETS[preset]["seeds"])
    return fields


def stage_configs(config: PipelineConfig, run_dir: Path, stage: Stage) -> list[Any]:
    """The recipe configs a stage runs (one per task for train-reward), built from preset, paths and overrides."""
    cls = importlib.import_module(stage.module).CONFIG
    base = stage_fields(config.preset, stage.name, parse_overrides(config.overrides))
    if "progress" in {f.name for f in dataclasses.fields(cls)}:
        base.setdefault("progress", config.progress)
    d = lambda name: str(run_dir / _BY_NAME[name].directory)  # noqa: E731
    if stage.name == "dataset":
        return [cls(out=d("dataset"), seed=config.seed, **base)]
    if stage.name == "finetune":
        extra = {"llava_dir": config.llava_dir} if base.get("backbone") == "llava" else {}
        return [cls(out=d("finetune"), dataset=d("dataset"), seed=config.seed, **extra, **base)]
    if stage.name == "evaluate-critic":
        return [cls(out=d("evaluate-critic"), runs=(d("finetune"),), dataset=d("dataset"),
                    llava_dir=config.llava_dir, **base)]
    if stage.name == "train-reward":
        return [cls(out=str(Path(d("train-reward")) / task), task=task, seed=config.seed, critic="criticgpt",
                    critic_run=d("finetune"), **base) for task in config.tasks]
    if stage.name == "compare-rewards":
        reward_dir = Path(d("train-reward"))
        return [cls(out=d("compare-rewards"), tasks=tuple(config.tasks), seeds=tuple(config.seeds),
                    reward_models=(f"criticgpt={reward_dir}/{{task}}/reward_model",),
                    liv=f"{reward_dir}/{{task}}/liv", critic_run=d("finetune"), **base)]
    if stage.name == "report":
        return [cls(run=str(run_dir), out=d("report"), **base)]
    raise AssertionError(stage.name)


def _settings(configs: list[Any]) -> list[dict]:
    return settings_without(configs, _FREE_FIELDS)


def stage_states(config: PipelineConfig) -> list[tuple[str, str, str]]:
    """``(stage, state, reason)`` of every stage of a run directory, as ``--dry-run`` prints them."""
    run_dir = Path(config.out)
    manifest = Manifest(run_dir)
    rows = []
    for stage in STAGES:
        configs = stage_configs(config, run_dir, stage)
        rows.append((stage.name, *stage_state(manifest, run_dir, stage, _settings(configs), stage.name in config.force,
                                              settings_defaults(configs))))
    return rows


def _check_paper_requirements(config: PipelineConfig, todo: list[Stage]) -> None:
    """Fail before any work when the paper preset cannot run here."""
    import torch

    needs_gpu = [s.name for s in todo if s.name in ("finetune", "evaluate-critic", "train-reward", "compare-rewards")]
    if needs_gpu and not torch.cuda.is_available():
        raise SystemExit(f"--preset paper runs {', '.join(needs_gpu)} on a CUDA GPU (LLaVA-1.5-7B fine-tuning and "
                         "inference, 300K-frame DrQ-v2), and torch sees none here (torch.cuda.is_available() is "
                         "False). Use --preset cpu on this machine, or run on a GPU machine.")
    if any(s.name in ("finetune", "evaluate-critic") for s in todo):
        from rlaif.critic.llava import check_llava_dir

        try:
            check_llava_dir(config.llava_dir)
        except (FileNotFoundError, ValueError) as exc:
            raise SystemExit(f"--llava-dir: {exc}") from None


def _run_stage(config: PipelineConfig, stage: Stage, configs: list[Any], run_dir: Path) -> None:
    if stage.name == "finetune" and config.finetune_procs > 1:
        launch_torchrun(["rlaif_recipes.cli", "finetune"], config.finetune_procs, config_to_dict(configs[0]),
                        run_dir / ".pipeline" / "finetune.json")
        return
    module = importlib.import_module(stage.module)
    for c in configs:
        module.run(c)


def run(config: PipelineConfig) -> dict:
    from torchrl.record.loggers import CSVLogger

    run_dir = Path(config.out)
    if config.dry_run:
        for name, state, reason in stage_states(config):
            print(f"{name:<16} {state:<8} {reason}")
        return {}
    run_dir.mkdir(parents=True, exist_ok=True)
    chosen = [s for s in STAGES if not config.stages or s.name in config.stages]
    if config.preset == "paper":
        _check_paper_requirements(config, chosen)
    header = {"pipeline": config_to_dict(config), "preset": config.preset,
              "seeds": {"dataset": config.seed, "critic": config.seed, "reward_model": config.seed,
                        "policy": list(config.seeds)}}
    t_start = time.time()
    summary = run_stages(run_dir, STAGES, chosen, configs_of=lambda st: stage_configs(config, run_dir, st),
                         settings_of=_settings, run_stage=lambda st, cs: _run_stage(config, st, cs, run_dir),
                         forced=config.force, tasks=config.tasks, header=header,
                         logger=CSVLogger(exp_name="pipeline", log_dir=str(run_dir / "logs")))
    total = time.time() - t_start
    print("\n| stage | this run | minutes (stage total) |\n|---|---|---:|")
    for name, what, seconds in summary:
        print(f"| {name} | {what} | {seconds / 60:.1f} |")
    report = run_dir / "report" / "report.html"
    print(f"\npipeline finished in {total / 60:.1f} min; manifest {run_dir / 'manifest.json'}"
          + (f"; report {report}" if report.exists() else ""))
    return json.loads((run_dir / "manifest.json").read_text())
