"""``rlaif collect``: record graded-quality Meta-World episodes into a trajectory store.

Writes into ``OUT/``: ``store/`` (the trajectory store), ``videos/*.mp4``,
``contact_sheet.png`` (one row per episode, labelled with task, quality,
success), ``summary.json`` (success rate per task and quality), ``config.json``
and TorchRL CSV logs under ``logs/``. Killed at any point and rerun with the
same arguments, it finishes the missing episodes and nothing else.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass

import rlaif  # noqa: F401  (selects the headless GL backend before torchrl imports mujoco)
from rlaif_recipes._config import cfg, start_run
from rlaif.collect import RecordingSettings, TrajectoryStore, collect_episodes, load_policy_factory, plan_episodes
from rlaif.envs import ALL_TASKS, TEST_TASKS, TRAIN_TASKS, get_task
from rlaif.utils import contact_sheet, write_video, write_png

TASK_SETS = {"train": TRAIN_TASKS, "test": TEST_TASKS, "all": ALL_TASKS}


@dataclass
class CollectConfig:
    """Record graded-quality Meta-World episodes (pixels at a stride, full-rate state)."""

    out: str = cfg("runs/collect", "output directory (store, videos, contact sheet, logs)")
    tasks: tuple[str, ...] = cfg(("reach", "button-press", "drawer-open"),
                                 "task names, or one of 'train', 'test', 'all' (the registry's splits)")
    episodes_per_task: int = cfg(3, "episodes recorded per task")
    qualities: tuple[float, ...] = cfg((0.0, 0.5, 1.0), "policy quality levels in [0, 1], cycled over episodes")
    seed: int = cfg(0, "base seed; each episode's seed derives from (seed, task, index)")
    policy: str = cfg("graded", "'graded' (expert mixed with held random actions), 'snapshots:DIR' (the SAC "
                                "policies `rlaif train-policy --policy-snapshots` runs under DIR saved; the quality "
                                "is the stage of training) or 'package.module:factory'")
    first_index: int = cfg(0, "index of each task's first episode: past an earlier collection's, a second policy "
                              "writes its episodes beside that one's in the same store")
    camera: str = cfg("corner2", "Meta-World camera")
    image_size: int = cfg(84, "frame side in pixels")
    frame_stride: int = cfg(5, "keep every k-th frame (state is kept at every step)")
    action_repeat: int = cfg(1, "Meta-World steps per recorded step")
    appearance: float = cfg(0.0, "render-time domain randomisation: each episode's colours and lights redrawn "
                                 "at this strength in [0, 1] (seeded by the episode; physics unchanged); 0: off")
    camera_jitter: float = cfg(0.0, "with --appearance: each episode's camera shifted by up to this many metres "
                                    "per axis (at most 0.1)")
    segmentation: int = cfg(0, "keep each stored frame's layout on a G x G grid (the shares of the arm, the task's "
                               "bodies and its goal markers, from MuJoCo's segmentation; G divides --image-size); "
                               "0: none")
    workers: int = cfg(1, "parallel recording processes")
    max_videos: int = cfg(9, "at most this many episodes are written as mp4")
    sheet_columns: int = cfg(8, "frames per contact-sheet row")
    progress: bool = cfg(True, "show a progress bar")

    def __post_init__(self) -> None:
        if len(self.tasks) == 1 and self.tasks[0] in TASK_SETS:
            self.tasks = tuple(TASK_SETS[self.tasks[0]])
        for task in self.tasks:
            get_task(task)  # an unknown name is refused here, with the closest valid ones
        if self.segmentation < 0 or (self.segmentation and self.image_size % self.segmentation):
            raise ValueError(f"--segmentation {self.segmentation} must be 0 or divide --image-size {self.image_size}")
        if not 0.0 <= self.appearance <= 1.0 or not 0.0 <= self.camera_jitter <= 0.1:
            raise ValueError(f"--appearance must be in [0, 1] and --camera-jitter in [0, 0.1] metres, got "
                             f"{self.appearance} and {self.camera_jitter}")
        factory = load_policy_factory(self.policy)  # a bad spec, or snapshots missing a task, before any episode
        missing = sorted(set(get_task(t).name for t in self.tasks) - set(getattr(factory, "tasks", self.tasks)))
        if missing:
            raise ValueError(f"--policy {self.policy} holds no snapshots of {', '.join(missing)}: train them with "
                             "`rlaif train-policy --agent sac --policy-snapshots --task TASK`, or drop them from --tasks")


def run(config: CollectConfig) -> dict:
    from torchrl.record.loggers import CSVLogger

    out = start_run(config)
    settings = RecordingSettings(config.camera, config.image_size, config.frame_stride, config.action_repeat,
                                 appearance=config.appearance, camera_jitter=config.camera_jitter,
                                 segmentation=config.segmentation)
    specs = plan_episodes(config.tasks, config.episodes_per_task, config.qualities, config.seed,
                          first_index=config.first_index)
    logger = CSVLogger(exp_name="collect", log_dir=str(out / "logs"))
    counter = {"n": 0}

    def log(meta):
        counter["n"] += 1
        logger.log_scalar("success", float(meta.success), step=counter["n"])
        logger.log_scalar("return", meta.episode_return, step=counter["n"])
        logger.log_scalar("quality", float(meta.quality), step=counter["n"])

    metas = collect_episodes(str(out / "store"), specs, settings=settings, policy=config.policy,
                             workers=config.workers, progress=config.progress, on_episode=log)

    store = TrajectoryStore(out / "store")
    rows = []
    for meta in metas[: config.max_videos]:
        frames = store.load(meta.episode_id)["frames", "pixels"]
        write_video(out / "videos" / f"{meta.episode_id}.mp4", frames, fps=10, scale=2)
        status = f"success@{meta.first_success_step}" if meta.success else "fail"
        rows.append((f"{meta.task}  q={meta.quality:.2f}  {status}  return={meta.episode_return:.0f}", frames))
    if rows:
        write_png(out / "contact_sheet.png", contact_sheet(rows, columns=config.sheet_columns))

    table: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for meta in metas:
        table[meta.task][f"{meta.quality:.2f}"].append(float(meta.success))
    summary = {
        "episodes": len(metas),
        "success_rate": {t: {q: sum(v) / len(v) for q, v in sorted(row.items())} for t, row in table.items()},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {len(metas)} episodes to {out / 'store'}; contact sheet {out / 'contact_sheet.png'}")
    return summary


CONFIG = CollectConfig
"""What ``rlaif`` parses the command line into before calling :func:`run` (see ``recipes/cli.py``)."""
