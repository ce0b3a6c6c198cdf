"""Resumable, deterministic collection of graded-quality episodes into a trajectory store.

Each episode is fully determined by its :class:`EpisodeSpec` (task, index,
quality, seed): the env is re-seeded and the policy reset from the spec, so a
rerun, another worker count or a resumed run writes the same data. Episodes
are rolled out with TorchRL's ``env.rollout`` on the state env at full rate,
rendering only every ``frame_stride``-th state through a rollout callback
(rendering dominates the cost: ~7 ms a frame against ~0.3 ms a physics step).
TorchRL's ``Collector`` yields fixed-size batches across episode boundaries
with no per-episode seeding, so it does not fit this job; it is used where
batches, not episodes, are the unit (policy training).
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from rlaif.collect.policies import GradedExpertPolicy
from rlaif.collect.store import EpisodeMeta, StoreMismatchError, TrajectoryStore
from rlaif.envs.metaworld import MetaWorldEnv, make_metaworld_env
from rlaif.envs.tasks import ALL_TASKS, get_task

__all__ = ["EpisodeSpec", "RecordingSettings", "plan_episodes", "record_episode", "collect_episodes", "load_policy_factory"]


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that determines one episode."""

    task: str
    index: int
    quality: float
    seed: int

    @property
    def episode_id(self) -> str:
        return f"{self.task}__{self.index:05d}"


@dataclass(frozen=True)
class RecordingSettings:
    """How episodes are recorded; fixed for a store (see :class:`TrajectoryStore`)."""

    camera: str = "corner2"
    image_size: int = 84
    frame_stride: int = 5
    action_repeat: int = 1
    appearance: float = 0.0
    """Render-time domain randomisation: each episode's colours and lights redrawn at this strength
    (:meth:`~rlaif.envs.MetaWorldEnv.randomise_appearance`, seeded by the episode); 0: the model's own."""
    camera_jitter: float = 0.0
    """With ``appearance``: each episode's camera shifted by up to this many metres per axis."""
    segmentation: int = 0
    """With ``G`` > 0 every stored frame also keeps its layout (``frames["segments"]``, ``uint8 [3, G, G]``: the
    share x 255 of each cell showing the arm, the task's bodies and its goal markers,
    :meth:`~rlaif.envs.MetaWorldEnv.segment_shares`); 0: none."""

    def to_dict(self) -> dict[str, Any]:
        out = {"camera": self.camera, "image_size": [self.image_size, self.image_size],
               "frame_stride": self.frame_stride, "action_repeat": self.action_repeat}
        if self.appearance or self.camera_jitter:  # only when set: the stores recorded before keep their settings
            out.update(appearance=self.appearance, camera_jitter=self.camera_jitter)
        if self.segmentation:
            out["segmentation"] = self.segmentation
        return out


def plan_episodes(tasks: Sequence[str], episodes_per_task: int, qualities: Sequence[float], seed: int, *,
                  first_index: int = 0) -> list[EpisodeSpec]:
    """The deterministic list of episodes for a collection run.

    Episode ``i`` of a task (``first_index`` <= ``i`` < ``first_index + episodes_per_task``) gets quality
    ``qualities[i % len(qualities)]`` and a seed derived from ``(seed, task, i)``, so adding tasks or episodes
    never changes the episodes already planned, and a second source (another policy) written into the same
    store from a ``first_index`` past the first one's episodes adds episodes beside them.
    """
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    if first_index < 0:
        raise ValueError(f"first_index must be >= 0, got {first_index}")
    if not qualities:
        raise ValueError("qualities must not be empty")
    for q in qualities:
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"every quality must lie in [0, 1], got {q}")
    specs = []
    for task in tasks:
        name = get_task(task).name
        task_index = ALL_TASKS.index(name)
        for i in range(first_index, first_index + episodes_per_task):
            episode_seed = int(np.random.SeedSequence([int(seed), task_index, i]).generate_state(1)[0])
            specs.append(EpisodeSpec(name, i, float(qualities[i % len(qualities)]), episode_seed))
    return specs


def load_policy_factory(spec: str) -> Callable[[str, float, int], Any]:
    """``"graded"`` (the default expert/random mixture), ``"snapshots:DIR"`` or ``"package.module:function"``.

    The factory is called as ``factory(task, quality, seed)`` and returns a
    TensorDict module writing ``"action"`` from ``"observation"`` (any TorchRL
    policy, e.g. one loaded from a checkpoint). If it has ``reset(seed)``, that
    is called before each episode. ``snapshots:DIR`` plays the SAC policies that
    ``rlaif train-policy --policy-snapshots`` runs under ``DIR`` saved, the
    quality read as the stage of training
    (:class:`~rlaif.agents.snapshots.SnapshotFactory`; ``snapshots`` is reserved).
    """
    if spec == "graded":
        return _graded_factory
    if spec.startswith("snapshots:"):
        from rlaif.agents.snapshots import SnapshotFactory

        return SnapshotFactory(spec.partition(":")[2])
    module_name, sep, attr = spec.partition(":")
    if not sep:
        raise ValueError(f"policy must be 'graded', 'snapshots:DIR' or 'package.module:function', got {spec!r}")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"cannot load policy factory {spec!r}: {exc}") from exc


def _graded_factory(task: str, quality: float, seed: int) -> GradedExpertPolicy:
    return GradedExpertPolicy(task, quality=quality, seed=seed)


def record_episode(env: MetaWorldEnv, policy, spec: EpisodeSpec, *, frame_stride: int, policy_name: str,
                   segment_grid: int = 0) -> tuple[TensorDict, EpisodeMeta]:
    """Roll out one episode; return its TensorDict (``steps`` + ``frames``) and metadata. With ``segment_grid``
    every kept frame's layout too (``frames["segments"]``, :attr:`RecordingSettings.segmentation`)."""
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    env.set_seed(spec.seed)
    if hasattr(policy, "reset"):
        policy.reset(spec.seed)
    td0 = env.reset()
    frames, segments = [], []

    def keep(env_):
        frames.append(env_.render_frame())
        if segment_grid:
            segments.append(np.round(env_.segment_shares(segment_grid) * 255).astype(np.uint8))

    keep(env)
    frame_steps = [0]
    counter = {"t": 0}

    def render_every_k(env_, _td):  # called after steps 1..T-1 (not after the final one)
        counter["t"] += 1
        if counter["t"] % frame_stride == 0:
            keep(env_)
            frame_steps.append(counter["t"])

    with torch.no_grad():
        steps = env.rollout(
            env.max_episode_steps, policy, tensordict=td0, auto_reset=False,
            break_when_any_done=True, callback=render_every_k,
        )
    num_steps = steps.shape[0]
    if frame_steps[-1] != num_steps:  # the final state is always kept
        keep(env)
        frame_steps.append(num_steps)
    success = steps["next", "success"].reshape(-1)
    first = int(success.float().argmax()) + 1 if bool(success.any()) else -1
    pixels = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()
    episode = TensorDict(
        {
            "steps": steps,
            "frames": TensorDict(
                {"pixels": pixels, "step": torch.tensor(frame_steps, dtype=torch.int64),
                 **({"segments": torch.from_numpy(np.stack(segments))} if segment_grid else {})},
                batch_size=[len(frames)]
            ),
        },
        batch_size=[],
    )
    meta = EpisodeMeta(
        episode_id=spec.episode_id,
        task=spec.task,
        seed=spec.seed,
        policy=policy_name,
        quality=spec.quality,
        num_steps=num_steps,
        success=first > 0,
        first_success_step=first,
        episode_return=float(steps["next", "env_reward"].sum()),
        initial_obj_to_target=float(steps[0]["info", "obj_to_target"]),
        final_obj_to_target=float(steps[-1]["next", "info", "obj_to_target"]),
        frame_stride=frame_stride,
        image_size=list(env.image_hw),
        camera=env.camera,
        action_repeat=env.action_repeat,
    )
    return episode, meta


class _Recorder:
    """Keeps one env alive per process; a task change closes the old env first
    (OSMesa is only trusted here with one live renderer per model switch)."""

    def __init__(self, store_root: str, settings: RecordingSettings, policy: str) -> None:
        self.store = TrajectoryStore(store_root, settings=settings.to_dict())
        self.settings = settings
        self.policy_name = policy
        self.factory = load_policy_factory(policy)
        self.env: MetaWorldEnv | None = None

    def __call__(self, spec: EpisodeSpec) -> EpisodeMeta:
        if self.env is None or self.env.task.name != spec.task:
            if self.env is not None:
                self.env.close()
            self.env = make_metaworld_env(
                spec.task, camera=self.settings.camera, image_size=self.settings.image_size,
                action_repeat=self.settings.action_repeat, from_pixels=False, seed=spec.seed,
            )
        if self.settings.appearance or self.settings.camera_jitter:
            self.env.randomise_appearance(spec.seed, self.settings.appearance, self.settings.camera_jitter)
        policy = self.factory(spec.task, spec.quality, spec.seed)
        episode, meta = record_episode(
            self.env, policy, spec, frame_stride=self.settings.frame_stride, policy_name=self.policy_name,
            segment_grid=self.settings.segmentation,
        )
        self.store.write(episode, meta)
        return meta


_WORKER: _Recorder | None = None


def _init_worker(store_root: str, settings: RecordingSettings, policy: str) -> None:
    global _WORKER
    torch.set_num_threads(1)
    _WORKER = _Recorder(store_root, settings, policy)


def _work(spec: EpisodeSpec) -> EpisodeMeta:
    assert _WORKER is not None
    return _WORKER(spec)


def collect_episodes(
    store_root: str,
    specs: Iterable[EpisodeSpec],
    *,
    settings: RecordingSettings = RecordingSettings(),
    policy: str = "graded",
    workers: int = 1,
    progress: bool = True,
    on_episode: Callable[[EpisodeMeta], None] | None = None,
) -> list[EpisodeMeta]:
    """Record every spec not yet in the store; return the metadata of all specs.

    Resumable: episodes already in the store are skipped (after checking they
    were recorded from the same spec and policy), half-written ones are
    discarded. One writer per store at a time.

    Args:
        store_root: trajectory store directory.
        specs: from :func:`plan_episodes`.
        settings: recording settings (must match an existing store).
        policy: ``"graded"`` or ``"package.module:function"`` (see :func:`load_policy_factory`).
        workers: processes recording in parallel (spawned; each owns its env).
        progress: show a tqdm bar.
        on_episode: called with each newly written episode's metadata.
    """
    specs = list(specs)
    ids = [s.episode_id for s in specs]
    if len(set(ids)) != len(ids):
        raise ValueError("duplicate episode ids in the plan")
    load_policy_factory(policy)  # fail early on a bad policy spec
    store = TrajectoryStore(store_root, settings=settings.to_dict())
    store.clear_partial()
    todo = []
    for spec in specs:
        if spec.episode_id in store:
            meta = store.meta(spec.episode_id)
            if (meta.seed, meta.quality, meta.policy) != (spec.seed, spec.quality, policy):
                raise StoreMismatchError(
                    f"episode {spec.episode_id} in {store_root} was recorded with seed={meta.seed}, "
                    f"quality={meta.quality}, policy={meta.policy!r}, but this run plans seed={spec.seed}, "
                    f"quality={spec.quality}, policy={policy!r}. Use another output directory or the same arguments."
                )
        else:
            todo.append(spec)
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="collect", unit="ep", disable=not progress)
    try:
        if workers <= 1:
            recorder = _Recorder(store_root, settings, policy)
            try:
                for spec in todo:
                    meta = recorder(spec)
                    bar.update(1)
                    if on_episode is not None:
                        on_episode(meta)
            finally:
                if recorder.env is not None:
                    recorder.env.close()
        elif todo:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker, initargs=(store_root, settings, policy)) as pool:
                for meta in pool.imap_unordered(_work, todo, chunksize=1):
                    bar.update(1)
                    if on_episode is not None:
                        on_episode(meta)
    finally:
        bar.close()
    return [store.meta(i) for i in ids]
