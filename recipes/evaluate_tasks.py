"""``rlaif evaluate-tasks``: does a fine-tuned critic transfer to Meta-World tasks of your choice?

For tasks that the critic never saw in training (a task of the training split
of the critic's dataset is refused, before any work), this collects graded
episodes with the recording settings of the critic's own dataset
(``OUT/trajectories``), builds pairs with the same rule, segment length,
frames and analysis style (``OUT/dataset``, every task a test task), and
writes the same Table 1 files as ``rlaif evaluate-critic`` for the critic's
final checkpoint (``OUT/table1/``; columns Test and Hard Test, one row per
task in ``OUT/per_task.json`` / ``.md``). Every step resumes when rerun.

Example::

    rlaif evaluate-tasks --critic-run runs/pipeline/critic --tasks door-lock,door-unlock \\
        --out runs/transfer
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import rlaif  # noqa: F401  (headless GL backend before torchrl imports mujoco)
from rlaif_recipes._config import InputError, cfg, start_run
from rlaif.envs.tasks import ALL_TASKS, get_task
from rlaif.utils import atomic_write_text


DEFAULT_TASKS = ("door-lock", "door-unlock")
"""Two tasks outside both of the registry's splits (:data:`rlaif.envs.TRAIN_TASKS`, :data:`rlaif.envs.TEST_TASKS`):
no critic built with the default dataset saw them."""


@dataclass
class EvaluateTasksConfig:
    """Table 1 of a fine-tuned critic on Meta-World tasks it never saw in training."""

    critic_run: str = cfg("runs/critic", "fine-tuning run directory (rlaif finetune --out)")
    tasks: tuple[str, ...] = cfg(DEFAULT_TASKS, "Meta-World tasks to score, none of the critic's training split "
                                                "(default: two tasks outside both of the registry's splits)")
    out: str = cfg("runs/evaluate_tasks", "output directory")
    episodes_per_task: int = cfg(20, "graded episodes collected per task")
    pairs_per_task: int = cfg(80, "pairs per task in the Test column (ties are drawn and then excluded)")
    hard_pairs_per_task: int = cfg(20, "close pairs per task in the Hard Test column")
    qualities: tuple[float, ...] = cfg((0.0, 0.25, 0.5, 0.75, 1.0), "policy quality levels, cycled over episodes")
    seed: int = cfg(1, "seed of collection and pairing")
    workers: int = cfg(2, "collection processes")
    batch_size: int = cfg(16, "pairs per generation batch")
    device: str = cfg("cpu", "cpu or cuda")
    progress: bool = cfg(True, "show progress bars")

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("give at least one task (--tasks a,b)")
        for t in self.tasks:
            get_task(t)  # unknown names fail here, with the closest registry names
        if self.episodes_per_task < 4:
            raise ValueError(f"episodes_per_task must be >= 4 (Test and Hard Test each need two), "
                             f"got {self.episodes_per_task}")
        if self.pairs_per_task < 1 or self.hard_pairs_per_task < 1:
            raise ValueError("pairs_per_task and hard_pairs_per_task must be positive")


CONFIG = EvaluateTasksConfig


def critic_dataset_manifest(critic_run: Path) -> dict:
    """The manifest of the dataset a fine-tuning run was trained on (its recording and pairing settings)."""
    config_path = critic_run / "config.json"
    if not config_path.exists() or not (critic_run / "critic.json").exists():
        raise InputError(f"{critic_run} is not a fine-tuning run (no config.json / critic.json); "
                         f"train one with `rlaif finetune --out {critic_run}`")
    dataset = Path(json.loads(config_path.read_text())["dataset"])
    manifest = dataset / "dataset.json"
    if not manifest.exists():
        raise InputError(f"the critic's dataset {dataset} is gone ({manifest.name} missing): its recording "
                         "and pairing settings are needed to build comparable pairs")
    return json.loads(manifest.read_text())


def check_unseen(tasks: tuple[str, ...], critic_run: Path) -> dict:
    """The critic's dataset manifest, once ``tasks`` are known to be none of its training tasks (:class:`InputError`
    naming the training split otherwise); reads two JSON files, before any work."""
    if not (critic_run / "checkpoints" / "frac_1" / "trainable.safetensors").exists():
        from rlaif.envs.tasks import TRAIN_TASKS

        seen = sorted(set(tasks) & set(TRAIN_TASKS))
        if seen:  # no critic to ask which tasks it saw: every preset's critic trains on the paper's training split
            raise InputError(f"{', '.join(seen)}: in the training split ({len(TRAIN_TASKS)} tasks: "
                             f"{', '.join(TRAIN_TASKS)}); evaluate-tasks scores tasks the critic never saw, e.g. "
                             f"{', '.join(DEFAULT_TASKS)}")
        raise InputError(f"{critic_run} has no final checkpoint (checkpoints/frac_1); finish it with "
                         "`rlaif finetune` first")
    manifest = critic_dataset_manifest(critic_run)
    trained_on = set(manifest["config"]["train_tasks"])
    seen = sorted(set(tasks) & trained_on)
    if seen:
        unseen = [t for t in dict.fromkeys((*DEFAULT_TASKS, *ALL_TASKS)) if t not in trained_on][:3]
        raise InputError(f"{', '.join(seen)}: in the training split of this critic's dataset ({len(trained_on)} "
                         f"tasks: {', '.join(sorted(trained_on))}); evaluate-tasks scores tasks the critic never "
                         f"saw, e.g. {', '.join(unseen)}")
    return manifest


def run(config: EvaluateTasksConfig) -> dict:
    tasks = tuple(get_task(t).name for t in config.tasks)
    manifest = check_unseen(tasks, Path(config.critic_run))  # before the heavy imports and any collection

    from rlaif_recipes.evaluate_critic import EvaluateCriticConfig, run as evaluate
    from rlaif.collect import RecordingSettings, collect_episodes, plan_episodes
    from rlaif.data import DatasetConfig, PreferenceRule, build_dataset

    critic_run = Path(config.critic_run)
    out = start_run(config)
    settings = manifest["store"]["settings"]
    recording = RecordingSettings(settings["camera"], int(settings["image_size"][0]), int(settings["frame_stride"]),
                                  int(settings.get("action_repeat", 1)))
    store = out / "trajectories"
    specs = plan_episodes(tasks, config.episodes_per_task, config.qualities, config.seed)
    collect_episodes(str(store), specs, settings=recording, workers=config.workers, progress=config.progress)

    dc = manifest["config"]
    dataset_config = DatasetConfig(
        pairs_per_task=config.pairs_per_task, hard_pairs_per_task=config.hard_pairs_per_task,
        segment_length=dc["segment_length"], frame_stride=dc["frame_stride"], num_frames=dc["num_frames"],
        hard_fraction=dc["hard_fraction"], per_task_sets=(), train_tasks=(), test_tasks=tasks,
        rule=PreferenceRule(**dc["rule"]), analysis_style=dc.get("analysis_style", "simulator"), seed=config.seed,
        write_videos=False)
    build_dataset(store, out / "dataset", dataset_config, progress=config.progress)
    have = json.loads((out / "dataset" / "dataset.json").read_text())["splits"]
    splits = tuple(s for s in ("test", "hard_test") if s in have)  # no close pairs among few episodes: no Hard Test
    result = evaluate(EvaluateCriticConfig(
        out=str(out / "table1"), runs=(str(critic_run),), dataset=str(out / "dataset"), splits=splits,
        fractions=(1.0,), max_pairs=None, diagnostics=False, batch_size=config.batch_size, device=config.device,
        progress=config.progress))
    per_task = per_task_scores(out / "table1", out / "dataset")
    atomic_write_text(out / "per_task.json", json.dumps(per_task, indent=2))
    lines = ["| task | Test (binary) | Test (free) | Hard Test (binary) |", "|---|---:|---:|---:|"]
    for task, row in per_task.items():
        cell = lambda r: "" if r is None else f"{r['accuracy']:.3f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] (n={r['pairs']})"  # noqa: E731
        lines.append(f"| {task} | {cell(row.get('test_binary'))} | {cell(row.get('test_free'))} | "
                     f"{cell(row.get('hard_test_binary'))} |")
    atomic_write_text(out / "per_task.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return {"table1": result, "per_task": per_task}


def per_task_scores(table_dir: Path, dataset_dir: Path) -> dict:
    """Accuracy per task and column from the final row's saved replies."""
    from rlaif.critic.diagnostics import accuracy_record

    entries = {}
    for split in ("test", "hard_test"):
        path = dataset_dir / f"{split}.json"
        if path.exists():
            entries.update({e["id"]: e["task"] for e in json.loads(path.read_text())})
    out: dict[str, dict] = {}
    for split in ("test", "hard_test"):
        path = table_dir / "replies" / "criticgpt" / f"{split}.jsonl"
        if not path.exists():
            continue
        by_task: dict[str, list[dict]] = {}
        for line in path.read_text().splitlines():
            r = json.loads(line)
            by_task.setdefault(entries[r["id"]], []).append(r)
        for task, recs in sorted(by_task.items()):
            row = out.setdefault(task, {})
            row[f"{split}_binary"] = accuracy_record(sum(r["binary_verdict"] == r["truth"] for r in recs), len(recs))
            row[f"{split}_free"] = accuracy_record(sum(r["verdict"] == r["truth"] for r in recs), len(recs),
                                                   abstained=sum(r["verdict"] is None for r in recs))
    return out
