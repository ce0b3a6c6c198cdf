"""``rlaif dataset``: build the critic's instruction-following dataset (seed paper §3.1).

Collects graded-quality episodes into ``OUT/trajectories`` first when no
``--store`` is given (resumable, see ``rlaif collect``), then builds
``OUT/`` : ``train.json``, ``test.json``, ``hard_test.json`` and the per-task
sets in LLaVA conversation format, ``frames/`` (the shown frames as ``.npy``
chunks), ``videos/<split>/<id>.mp4``, ``card.md``/``card.json``/
``card_labels.png`` and ``preview/`` (a sample per split with its
conversation). Deterministic for a seed; killed and rerun with the same
arguments it resumes. ``--snapshots DIR`` adds, beside the graded episodes of
every training task, episodes played by the SAC policies that
``rlaif train-policy --agent sac --policy-snapshots`` runs under ``DIR`` saved
at stages of training (the paper's trajectories; ``benchmarks/critic_inputs.sh``
step 3 trains them).

Presets (every field can still be overridden):

* ``cpu`` (default): the 16 + 5 tasks, 12 episodes each at 64x64, segments of
  250 steps, 8 frames each, 40 pairs per task; about 4 minutes on 2 cores.
* ``paper``: 100 episodes per task at 224x224, 1,500 pairs per task (24K train,
  7.5K test), for a machine with many cores or a GPU (EGL rendering).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Optional

import rlaif  # noqa: F401  (headless GL backend before torchrl imports mujoco)
from rlaif_recipes._config import apply_preset, cfg, start_run
from rlaif.collect import RecordingSettings, collect_episodes, plan_episodes
from rlaif.data import DatasetConfig, PreferenceRule, build_dataset
from rlaif.envs import TEST_TASKS, TRAIN_TASKS

PRESETS = {
    "cpu": dict(camera="corner2", episodes_per_task=30, image_size=64, store_frame_stride=5, workers=2, segment_length=250,
                frame_stride=10, num_frames=8, pairs_per_task=300, test_pairs_per_task=100, hard_pairs_per_task=30,
                # the verdict first, then its analysis (docs/experiments/critic.md E72: on held-out training tasks
                # free generation 0.253 -> 0.462 and the binary judgement 0.582 -> 0.627, both orders)
                analysis_style="grounded", verdict_first=True),
    "paper": dict(camera="corner2", episodes_per_task=100, image_size=224, store_frame_stride=5, workers=8, segment_length=250,
                  frame_stride=10, num_frames=8, pairs_per_task=1500, test_pairs_per_task=None,
                  hard_pairs_per_task=300, analysis_style="simulator", verdict_first=False),
}


@dataclass
class DatasetRecipeConfig:
    """Build the CriticGPT instruction dataset (collecting trajectories first if needed)."""

    PRESET_STAGE: ClassVar[str] = "dataset"
    """``--preset P`` at the command line: the defaults are ``rlaif pipeline --preset P``'s dataset settings."""

    out: str = cfg("runs/dataset", "output directory of the dataset")
    preset: str = cfg("cpu", "'cpu' or 'paper': the defaults of every field left unset")
    store: Optional[str] = cfg(None, "existing trajectory store; default OUT/trajectories, collected if missing")
    seed: int = cfg(0, "seed of collection, split assignment, pairing and templates")
    train_tasks: tuple[str, ...] = cfg(TRAIN_TASKS, "fine-tuning tasks (default: the registry's 16)")
    test_tasks: tuple[str, ...] = cfg(TEST_TASKS, "held-out tasks (default: the registry's 5)")
    per_task_sets: tuple[str, ...] = cfg(("plate-slide-side", "button-press-topdown-wall", "button-press-hard"),
                                         "Table 1's per-task sets; a '-hard' suffix makes a hard-pairs set")
    train_sources: tuple[str, ...] = cfg((), "only episodes of these sources in the train split (graded: the "
                                             "scripted experts; snapshots: `rlaif collect --policy snapshots:DIR`); "
                                             "empty: every episode. The other splits keep every source")
    # collection (used only when the store has to be collected)
    episodes_per_task: Optional[int] = cfg(None, "episodes collected per task")
    snapshots: Optional[str] = cfg(None, "SAC runs under this directory (`rlaif train-policy --agent sac "
                                         "--policy-snapshots`, one per training task): every training task gets "
                                         "--snapshot-episodes-per-task more episodes played by the policies they "
                                         "saved, beside the graded ones (the paper's trajectories: SAC saved at "
                                         "stages of training); the quality levels pick the stage")
    snapshot_episodes_per_task: int = cfg(20, "episodes per training task played by --snapshots")
    qualities: tuple[float, ...] = cfg((0.0, 0.25, 0.5, 0.75, 1.0), "policy quality levels, cycled over episodes")
    camera: Optional[str] = cfg(None, "Meta-World camera of the collected episodes; the critic, its reward models "
                                      "and the policy's env then see the tasks from it")
    image_size: Optional[int] = cfg(None, "frame side of the collected episodes")
    store_frame_stride: Optional[int] = cfg(None, "frames kept every k steps when collecting")
    workers: Optional[int] = cfg(None, "collection processes")
    # dataset
    segment_length: Optional[int] = cfg(None, "env steps per compared segment; 0 = whole episodes")
    frame_stride: Optional[int] = cfg(None, "steps between candidate frames of a segment")
    num_frames: Optional[int] = cfg(None, "frames per segment shown to the critic")
    pairs_per_task: Optional[int] = cfg(None, "pairs per task in train/test and per-task sets (paper 1500)")
    hard_pairs_per_task: Optional[int] = cfg(None, "pairs per task in the hard sets")
    test_pairs_per_task: Optional[int] = cfg(None, "pairs per task in the test split (None: pairs_per_task)")
    analysis_style: Optional[str] = cfg(None, "'grounded' (what the shown frames show: completed or not, from "
                                              "which frame, a coarse progress level) or 'simulator' (god's-eye "
                                              "steps, centimetres, mean reward)")
    verdict_first: Optional[bool] = cfg(None, "the critique states its verdict first, then its analysis (the free "
                                              "reading cannot follow claims the frames do not ground); --preset "
                                              "cpu: on; paper: the paper's chain of thought, analysis then verdict")
    time_margin: float = cfg(0.1, "both succeed: first-success gaps up to this fraction of the segment tie")
    progress_margin: float = cfg(0.1, "both fail: progress gaps up to this tie")
    write_videos: bool = cfg(True, "write one side-by-side mp4 per sample")
    video_scale: int = cfg(2, "upscaling of the mp4 frames")
    overwrite: bool = cfg(False, "replace a dataset built with other settings in OUT")
    progress: bool = cfg(True, "show progress bars")

    def __post_init__(self) -> None:
        apply_preset(self, PRESETS)
        from rlaif.data.templates import ANALYSIS_STYLES
        from rlaif.envs import get_task

        # every name is checked here, before hours of collection (get_task suggests the closest names)
        for name in (*self.train_tasks, *self.test_tasks):
            get_task(name)
        both = set(self.train_tasks) & set(self.test_tasks)
        if both:
            raise ValueError(f"{', '.join(sorted(both))} in both --train-tasks and --test-tasks")
        for name in self.per_task_sets:
            base = name[: -len("-hard")] if name.endswith("-hard") else name
            get_task(base)
            if base not in (*self.train_tasks, *self.test_tasks):
                raise ValueError(f"per-task set {name!r}: {base!r} is neither a train nor a test task")
        from rlaif.envs.metaworld import check_camera

        check_camera(self.camera)
        if self.analysis_style not in ANALYSIS_STYLES:
            raise ValueError(f"analysis_style must be one of {ANALYSIS_STYLES}, got {self.analysis_style!r}")
        for k in ("episodes_per_task", "image_size", "store_frame_stride", "workers", "frame_stride", "num_frames",
                  "pairs_per_task", "hard_pairs_per_task"):
            if getattr(self, k) is not None and getattr(self, k) < 1:
                raise ValueError(f"{k} must be >= 1, got {getattr(self, k)}")
        if self.snapshots is not None:
            self._check_snapshots()
        if self.store and not (Path(self.store) / "store.json").exists():
            raise FileNotFoundError(f"--store {self.store} is not a trajectory store (no store.json); run "
                                    "`rlaif collect` first, or leave --store unset to collect into OUT")

    def _check_snapshots(self) -> None:
        """--snapshots is refused before any episode when it cannot play every training task."""
        from rlaif.collect import load_policy_factory
        from rlaif.envs import get_task

        if self.store:
            raise ValueError("--snapshots collects into the dataset's own store; with --store, add the snapshot "
                             "episodes to it with `rlaif collect --policy snapshots:DIR --first-index N` instead")
        if self.snapshot_episodes_per_task < 1:
            raise ValueError(f"snapshot_episodes_per_task must be >= 1, got {self.snapshot_episodes_per_task}")
        factory = load_policy_factory(f"snapshots:{self.snapshots}")
        missing = sorted({get_task(t).name for t in self.train_tasks} - set(factory.tasks))
        if missing:
            raise ValueError(f"--snapshots {self.snapshots} holds no snapshots of {', '.join(missing)}: train them "
                             "with `rlaif train-policy --agent sac --policy-snapshots --task TASK` "
                             "(benchmarks/critic_inputs.sh step 3 trains all 16)")


def run(config: DatasetRecipeConfig) -> dict:
    out = start_run(config)
    tasks = tuple(config.train_tasks) + tuple(config.test_tasks)
    store = Path(config.store) if config.store else out / "trajectories"
    if not config.store:
        settings = RecordingSettings(config.camera, config.image_size, config.store_frame_stride, 1)
        specs = plan_episodes(tasks, config.episodes_per_task, config.qualities, config.seed)
        collect_episodes(str(store), specs, settings=settings, workers=config.workers, progress=config.progress)
        if config.snapshots is not None:  # past the graded episodes' indices, so beside them in the same store
            specs = plan_episodes(tuple(config.train_tasks), config.snapshot_episodes_per_task, config.qualities,
                                  config.seed, first_index=config.episodes_per_task)
            collect_episodes(str(store), specs, settings=settings, policy=f"snapshots:{config.snapshots}",
                             workers=config.workers, progress=config.progress)
    elif not (store / "store.json").exists():
        raise FileNotFoundError(f"--store {store} is not a trajectory store (no store.json); run `rlaif collect` first")
    dataset_config = DatasetConfig(
        pairs_per_task=config.pairs_per_task,
        hard_pairs_per_task=config.hard_pairs_per_task,
        test_pairs_per_task=config.test_pairs_per_task,
        analysis_style=config.analysis_style,
        verdict_first=config.verdict_first,
        segment_length=config.segment_length or None,
        frame_stride=config.frame_stride,
        num_frames=config.num_frames,
        rule=PreferenceRule(time_margin=config.time_margin, progress_margin=config.progress_margin),
        seed=config.seed,
        write_videos=config.write_videos,
        video_scale=config.video_scale,
        train_tasks=tuple(config.train_tasks),
        test_tasks=tuple(config.test_tasks),
        per_task_sets=tuple(config.per_task_sets),
        train_sources=tuple(config.train_sources) or None,
    )
    card = build_dataset(store, out, dataset_config, progress=config.progress, overwrite=config.overwrite)
    print(f"dataset at {out}: {card['samples_per_split']}; card {out / 'card.md'}")
    return card


CONFIG = DatasetRecipeConfig
"""What ``rlaif`` parses the command line into before calling :func:`run` (see ``recipes/cli.py``)."""
