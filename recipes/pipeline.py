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
``compare-rewards`` policies with sparse / LIV / critic reward, Figures    ``RUN/policy``
                    3-4 (``rlaif compare-rewards``)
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

Presets (``--overrides STAGE.FIELD=VALUE`` changes any stage field):

* ``cpu``: this 2-core machine, about 45 minutes (see the README's table):
  the dataset's cpu preset, the compact critic with lighter pretraining than
  the Table 1 run, the reward model on ``reach`` (a task the critic never
  saw), SAC on state with the pixel reward, 2 seeds x 10K frames.
* ``paper``: the seed paper's scale on a GPU: LLaVA-1.5-7B from
  ``--llava-dir`` (LoRA r128), 16 + 5 tasks with 1.5K pairs per task, DrQ-v2
  for 300K frames x 3 seeds on four test tasks. Refuses to start without the
  weights directory or a CUDA GPU.
* ``smoke``: tiny everything, a few minutes; checks that the chain runs, its
  numbers mean nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
import typing
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Optional

import rlaif  # noqa: F401  (headless GL backend before torchrl imports mujoco)
from recipes._config import _caster, cfg, config_to_dict

__all__ = ["PipelineConfig", "STAGES", "PRESETS", "run", "tree_digest", "stage_states"]


@dataclass(frozen=True)
class Stage:
    name: str
    module: str  # recipes.<module>, with CONFIG and run(config)
    directory: str  # below the run directory
    inputs: tuple[str, ...]  # stages whose outputs it reads
    required: tuple[str, ...]  # files (relative to the stage directory) a finished stage has; {task} expands
    description: str


STAGES: tuple[Stage, ...] = (
    Stage("dataset", "recipes.dataset", "dataset", (), ("dataset.json", "card.md"),
          "collect graded trajectories and build the instruction dataset"),
    Stage("finetune", "recipes.finetune", "critic", ("dataset",), ("critic.json", "checkpoints/frac_1"),
          "fine-tune CriticGPT (frozen encoder + LM, LoRA + projector)"),
    Stage("evaluate-critic", "recipes.evaluate_critic", "table1", ("dataset", "finetune"),
          ("table1.json", "table1_binary.json", "diagnostics.json"),
          "Table 1: the critic's accuracy per split, and the diagnostics of where it fails"),
    Stage("train-reward", "recipes.train_reward", "reward", ("dataset", "finetune"),
          ("{task}/reward_model/model.json", "{task}/liv/liv.json", "{task}/reward_quality.json"),
          "label segment pairs with the critic, train the reward model (PEBBLE loss), Figure 5"),
    Stage("compare-rewards", "recipes.compare_rewards", "policy", ("train-reward",),
          ("results.json", "success_curves.png"), "train policies with sparse / LIV / critic reward, Figures 3-4"),
    Stage("report", "recipes.report", "report", ("dataset", "evaluate-critic", "train-reward", "compare-rewards"),
          ("report.html", "report.md"), "write the HTML + markdown report"),
)
_BY_NAME = {s.name: s for s in STAGES}
# Directories inside stage outputs that hold resume state or logs, not results: not hashed.
_UNHASHED_DIRS = {"logs", "state", "checkpoint", "replay_scratch"}
# Fields that change how a stage runs, not what it produces: not compared for staleness.
_FREE_FIELDS = {"progress", "threads"}

PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {
        "tasks": ("reach",), "seeds": (0, 1),
        "dataset": {"preset": "cpu"},
        # the design the README's ablation table selected on held-out episodes of training tasks: an LM
        # pretrained on frame transcripts, one token per frame, stage 1 aligned to the transcript's embeddings
        "finetune": {"vision_steps": 1500, "lm_steps": 400, "mm_steps": 500, "epochs": 4.0, "tokens_per_frame": 1,
                     "lm_transcript": True, "mm_align": 1.0},
        # every non-tie pair of every column but Train (400 of its ~3,600)
        "evaluate-critic": {"fractions": (1.0,), "max_pairs": None, "train_max_pairs": 400},
        "train-reward": {"episodes": 30, "image_size": 64, "segment_frames": 50, "train_pairs": 200,
                         "val_pairs": 100, "epochs": 4, "workers": 2, "critic_verdict": "scored",
                         # the compact critic prefers the second trajectory shown: judge both orders (measured:
                         # held-out pair agreement of the reward model 0.11 without, 0.77 with)
                         "critic_swap": True},
        "compare-rewards": {"preset": "cpu", "frames": 10_000, "eval_every": 5000, "eval_episodes": 5},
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
        "finetune": {"vision_steps": 3, "lm_steps": 3, "mm_steps": 3, "vocab_size": 300, "lm_dim": 32,
                     "lm_layers": 1, "lm_heads": 2, "lm_ffn": 64, "vision_dim": 16, "vision_channels": 8,
                     "batch_size": 4, "micro_batch": 2, "lora_rank": 2, "tokens_per_frame": 1, "epochs": 1.0,
                     "threads": 1},
        "evaluate-critic": {"fractions": (1.0,), "max_pairs": 4, "train_max_pairs": 4, "max_new_tokens": 16,
                            "diagnostic_pairs": 4},
        "train-reward": {"episodes": 5, "image_size": 32, "segment_frames": 5, "train_pairs": 12, "val_pairs": 8,
                         "epochs": 1, "ensemble_size": 2, "channels": 8, "hidden": 16, "batch_size": 8,
                         "liv_steps": 3, "workers": 1, "critic_verdict": "scored"},
        "compare-rewards": {"preset": "cpu", "frames": 100, "seed_frames": 50, "eval_every": 100,
                            "eval_episodes": 1, "hidden_dim": 16, "batch_size": 8},
        "report": {},
    },
}


@dataclass
class PipelineConfig:
    """Run the seed paper's pipeline end to end into one run directory (resumable stage by stage)."""

    out: str = cfg("runs/pipeline", "run directory; every stage writes below it, manifest.json describes it")
    preset: str = cfg("cpu", "cpu (this 2-core machine, ~45 min) | paper (GPU, LLaVA-1.5-7B, 300K-frame DrQ-v2) | "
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
                             "(`huggingface-cli download llava-hf/llava-1.5-7b-hf --local-dir DIR` on a machine "
                             "with network access)")
        if self.finetune_procs < 1:
            raise ValueError(f"finetune_procs must be >= 1, got {self.finetune_procs}")
        self.overrides = tuple(_join_overrides(self.overrides))
        parse_overrides(self.overrides)  # fail now, at the command line, on a bad entry


CONFIG = PipelineConfig


# ------------------------------------------------------------------ overrides
_OVERRIDE = re.compile(r"^([a-z][a-z-]*)\.([a-z_][a-z0-9_-]*)=(.*)$", re.S)
# fields the pipeline sets itself: where a stage reads and writes
_OWNED = {
    "dataset": {"out", "store", "seed"},
    "finetune": {"out", "dataset", "seed", "llava_dir"},
    "evaluate-critic": {"out", "runs", "dataset", "llava_dir"},
    "train-reward": {"out", "task", "seed", "critic", "critic_run"},
    "compare-rewards": {"out", "tasks", "seeds", "reward_models", "liv"},
    "report": {"run", "out"},
}


def _join_overrides(items) -> list[str]:
    """The CLI splits tuple flags on commas; glue back the pieces of comma-valued entries (``a.b=x,y``)."""
    joined: list[str] = []
    for item in items:
        if _OVERRIDE.match(item) or not joined:
            joined.append(item)
        else:
            joined[-1] += "," + item
    return joined


def parse_overrides(items) -> dict[str, dict[str, Any]]:
    """``STAGE.FIELD=VALUE`` strings -> ``{stage: {field: typed value}}``, checked against the stage configs."""
    result: dict[str, dict[str, Any]] = {}
    for item in items:
        m = _OVERRIDE.match(item)
        if not m:
            raise ValueError(f"override {item!r} is not STAGE.FIELD=VALUE (e.g. finetune.epochs=4)")
        stage, field, value = m.group(1), m.group(2).replace("-", "_"), m.group(3)
        if stage not in _BY_NAME:
            raise ValueError(f"override {item!r}: unknown stage {stage!r}; stages: {', '.join(_BY_NAME)}")
        cls = importlib.import_module(_BY_NAME[stage].module).CONFIG
        hints = typing.get_type_hints(cls)
        if field not in hints:
            raise ValueError(f"override {item!r}: {stage} has no field {field!r}; see `rlaif {stage} --help`")
        if field in _OWNED[stage]:
            raise ValueError(f"override {item!r}: the pipeline sets {stage}.{field} itself")
        tp = hints[field]
        if tp is bool or (typing.get_origin(tp) is typing.Union and set(typing.get_args(tp)) == {bool, type(None)}):
            if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(f"override {item!r}: {field} is a switch; give true or false")
            typed = value.lower() in ("true", "1", "yes")
        else:
            try:
                typed = _caster(tp)(value)
            except ValueError as exc:
                raise ValueError(f"override {item!r}: {exc}") from None
        result.setdefault(stage, {})[field] = typed
    return result


# ------------------------------------------------------------------ stage configs
def stage_configs(config: PipelineConfig, run_dir: Path, stage: Stage) -> list[Any]:
    """The recipe configs a stage runs (one per task for train-reward), built from preset, paths and overrides."""
    cls = importlib.import_module(stage.module).CONFIG
    base = dict(PRESETS[config.preset][stage.name])
    base.update(parse_overrides(config.overrides).get(stage.name, {}))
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
        base.setdefault("rewards", ("sparse", "liv", "reward_model"))
        # policies see the frames the rewards were trained on (the rewards refuse others)
        base.setdefault("image_size", stage_configs(config, run_dir, _BY_NAME["train-reward"])[0].image_size)
        reward_dir = Path(d("train-reward"))
        return [cls(out=d("compare-rewards"), tasks=tuple(config.tasks), seeds=tuple(config.seeds),
                    reward_models=(f"criticgpt={reward_dir}/{{task}}/reward_model",),
                    liv=f"{reward_dir}/{{task}}/liv", **base)]
    if stage.name == "report":
        return [cls(run=str(run_dir), out=d("report"), **base)]
    raise AssertionError(stage.name)


# ------------------------------------------------------------------ hashing
def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def tree_digest(root: Path, base: Path, cache: dict[str, dict] | None = None) -> dict[str, Any]:
    """sha256 over the (path, content hash) of every file below ``root`` except resume state and logs.

    ``cache`` maps a path (relative to ``base``) to its last ``size``/``mtime_ns``/``sha256``, so an
    unchanged file is not read again (the same shortcut git's index takes)."""
    cache = {} if cache is None else cache
    digest, count, total = hashlib.sha256(), 0, 0
    files = []
    if root.is_dir():
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = sorted(n for n in dirnames if n not in _UNHASHED_DIRS and not n.startswith("."))
            files += [Path(dirpath) / n for n in filenames if not n.startswith(".") and not n.endswith(".tmp")]
    for path in sorted(files):
        rel = path.relative_to(base).as_posix()
        st = path.stat()
        hit = cache.get(rel)
        if hit and hit["size"] == st.st_size and hit["mtime_ns"] == st.st_mtime_ns:
            sha = hit["sha256"]
        else:
            sha = _sha256_file(path)
            cache[rel] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha}
        digest.update(f"{rel}\0{sha}\n".encode())
        count, total = count + 1, total + st.st_size
    return {"sha256": digest.hexdigest(), "files": count, "bytes": total}


# ------------------------------------------------------------------ manifest
def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("rlaif", "torch", "torchrl", "tensordict", "transformers", "tokenizers", "metaworld", "mujoco",
                "gymnasium", "numpy", "opencv-python-headless", "safetensors"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _git_commit() -> str | None:
    root = Path(__file__).resolve().parents[1]
    try:
        proc = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (proc.stdout.strip() + ("+dirty" if dirty else "")) if proc.returncode == 0 else None


def _machine() -> dict[str, Any]:
    import torch

    info = {"platform": platform.platform(), "cpus": os.cpu_count(), "cuda": torch.cuda.is_available()}
    if info["cuda"]:
        info["gpus"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    return info


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


class Manifest:
    """``RUN/manifest.json``, rewritten atomically after every change; hash cache in ``RUN/.pipeline/``."""

    def __init__(self, run_dir: Path) -> None:
        self.path, self.cache_path = run_dir / "manifest.json", run_dir / ".pipeline" / "hashes.json"
        self.data: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {"stages": {}}
        self.cache: dict[str, dict] = json.loads(self.cache_path.read_text()) if self.cache_path.exists() else {}

    def save(self) -> None:
        for path, payload in ((self.path, self.data), (self.cache_path, self.cache)):
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(payload, indent=2))
            os.replace(tmp, path)

    def stage(self, name: str) -> dict[str, Any] | None:
        return self.data["stages"].get(name)


def _first_difference(a: Any, b: Any, prefix: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k, "<unset>") != b.get(k, "<unset>"):
                return _first_difference(a.get(k, "<unset>"), b.get(k, "<unset>"), f"{prefix}{k}.")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_difference(x, y, f"{prefix}{i}.")
    return f"{prefix.rstrip('.')}: {a!r} -> {b!r}"


def _settings(configs: list[Any]) -> list[dict]:
    return [{k: v for k, v in config_to_dict(c).items() if k not in _FREE_FIELDS} for c in configs]


def _state(manifest: Manifest, run_dir: Path, stage: Stage, configs: list[dict], forced: bool) -> tuple[str, str]:
    """``(state, reason)``; state is ``fresh``, ``resume`` (interrupted, same settings) or ``restart``."""
    rec = manifest.stage(stage.name)
    inputs = {dep: (manifest.stage(dep) or {}).get("outputs", {}).get("sha256") for dep in stage.inputs}
    if rec is None:
        return "restart", "never run"
    if rec.get("configs") != configs:
        return "restart", "settings changed (" + _first_difference(rec.get("configs"), configs) + ")"
    if rec.get("inputs") != inputs:
        changed = [d for d in stage.inputs if rec.get("inputs", {}).get(d) != inputs[d]]
        return "restart", f"inputs changed ({', '.join(changed)})"
    if forced:
        return "restart", "forced (--force)"
    if rec.get("status") != "done":
        return "resume", "interrupted; resuming from its checkpoints"
    now = tree_digest(run_dir / stage.directory, run_dir, manifest.cache)
    if now["sha256"] != rec.get("outputs", {}).get("sha256"):
        return "restart", "outputs missing or modified on disk"
    return "fresh", "done, same settings and inputs, outputs unchanged"


def stage_states(config: PipelineConfig) -> list[tuple[str, str, str]]:
    """``(stage, state, reason)`` of every stage of a run directory, as ``--dry-run`` prints them."""
    run_dir = Path(config.out)
    manifest = Manifest(run_dir)
    rows = []
    for stage in STAGES:
        configs = _settings(stage_configs(config, run_dir, stage))
        rows.append((stage.name, *_state(manifest, run_dir, stage, configs, stage.name in config.force)))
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
    module = importlib.import_module(stage.module)
    if stage.name == "finetune" and config.finetune_procs > 1:
        cfg_file = run_dir / ".pipeline" / "finetune.json"
        cfg_file.parent.mkdir(parents=True, exist_ok=True)
        cfg_file.write_text(json.dumps(config_to_dict(configs[0]), indent=2))
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
               str(config.finetune_procs), "-m", "recipes.cli", "finetune", "--config", str(cfg_file)]
        print("[pipeline] " + " ".join(cmd), flush=True)
        if subprocess.run(cmd).returncode != 0:
            raise SystemExit("[pipeline] the finetune stage failed under torchrun (see its output above)")
        return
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
    manifest = Manifest(run_dir)
    chosen = [s for s in STAGES if not config.stages or s.name in config.stages]
    for stage in chosen:  # a stage run on its own needs what it reads
        missing = [d for d in stage.inputs if d not in {s.name for s in chosen}
                   and (manifest.stage(d) or {}).get("status") != "done"]
        if missing:
            raise SystemExit(f"stage {stage.name} reads {', '.join(missing)}, which has not finished in {run_dir}; "
                             f"run `rlaif pipeline --out {run_dir} --stages {','.join(missing)}` first")
    if config.preset == "paper":
        _check_paper_requirements(config, chosen)
    manifest.data.update({
        "pipeline": config_to_dict(config), "preset": config.preset, "created": manifest.data.get("created", _now()),
        "versions": _versions(), "git_commit": _git_commit(), "machine": _machine(),
        "seeds": {"dataset": config.seed, "critic": config.seed, "reward_model": config.seed,
                  "policy": list(config.seeds)},
        "stage_order": [s.name for s in STAGES],
    })
    manifest.save()
    logger = CSVLogger(exp_name="pipeline", log_dir=str(run_dir / "logs"))
    t_start = time.time()
    summary = []
    for i, stage in enumerate(chosen, 1):
        configs = stage_configs(config, run_dir, stage)
        dicts = _settings(configs)
        state, reason = _state(manifest, run_dir, stage, dicts, stage.name in config.force)
        head = f"[pipeline {i}/{len(chosen)}] {stage.name}: {stage.description}"
        if state == "fresh":
            print(f"{head} -- fresh, skipped", flush=True)
            summary.append((stage.name, "fresh", manifest.stage(stage.name).get("seconds", 0.0)))
            continue
        print(f"{head} -- running ({reason}); elapsed {(time.time() - t_start) / 60:.1f} min", flush=True)
        target = run_dir / stage.directory
        if state == "restart" and target.exists():
            shutil.rmtree(target)
        inputs = {dep: manifest.stage(dep)["outputs"]["sha256"] for dep in stage.inputs}
        previous = manifest.stage(stage.name) or {}
        seconds_before = previous.get("seconds", 0.0) if state == "resume" else 0.0
        manifest.data["stages"][stage.name] = {"status": "running", "configs": dicts, "inputs": inputs,
                                               "started": _now(), "seconds": seconds_before}
        manifest.save()
        t0 = time.time()
        _run_stage(config, stage, configs, run_dir)
        required = [r.format(task=t) for r in stage.required for t in (config.tasks if "{task}" in r else [None])]
        absent = [r for r in required if not (target / r).exists()]
        if absent:
            raise SystemExit(f"[pipeline] stage {stage.name} finished without {', '.join(absent)} in {target}")
        seconds = seconds_before + time.time() - t0
        rec = manifest.data["stages"][stage.name]
        rec.update(status="done", finished=_now(), seconds=round(seconds, 2),
                   outputs=tree_digest(target, run_dir, manifest.cache))
        manifest.save()
        logger.log_scalar(f"seconds/{stage.name}", seconds, step=i)
        print(f"[pipeline {i}/{len(chosen)}] {stage.name} done in {seconds / 60:.1f} min", flush=True)
        summary.append((stage.name, "ran", seconds))
    total = time.time() - t_start
    print("\n| stage | this run | minutes (stage total) |\n|---|---|---:|")
    for name, what, seconds in summary:
        print(f"| {name} | {what} | {seconds / 60:.1f} |")
    report = run_dir / "report" / "report.html"
    print(f"\npipeline finished in {total / 60:.1f} min; manifest {run_dir / 'manifest.json'}"
          + (f"; report {report}" if report.exists() else ""))
    return manifest.data
