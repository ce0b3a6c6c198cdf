"""Building the instruction-following dataset from a trajectory store.

Phases, each resumable:

1. **plan** (deterministic for a seed, no writes): assign each task's episodes
   to exactly one split group, draw pairs of segments within a group, label
   them with :func:`~rlaif.data.outcome.compare_outcomes`, render the texts;
2. **frames**: the shown frames of every distinct segment go into a bank of
   ``.npy`` chunks (``frames/chunk_XXXXX.npy``, ``[n, K, 3, H, W]`` uint8), each
   written to a temporary name and renamed, so a killed build redoes at most
   one chunk and never leaves a truncated one under its final name;
3. **videos**: one side-by-side mp4 per sample (trajectory 1 left, 2 right),
   also written then renamed;
4. **index**: ``{split}.json`` (LLaVA conversation format), the card and last
   ``dataset.json``, whose presence marks a finished build.

Samples never repeat: they exist only in the split files, written whole in
phase 4 from the deterministic plan.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import random
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from rlaif.collect.store import TrajectoryStore, episode_source
from rlaif.data.outcome import (
    PreferenceRule, SegmentOutcome, ShownFrames, compare_outcomes, frame_oracle, preference_to_verdict,
    segment_outcome, shown_frames,
)
from rlaif.data.templates import (
    ANALYSIS_STYLES, analysis_parts, build_turns, render_evaluation, render_instruction, render_question,
)
from rlaif.envs.tasks import TEST_TASKS, TRAIN_TASKS, get_task
from rlaif.utils.io import atomic_write_bytes, atomic_write_text

__all__ = ["DATASET_SCHEMA_VERSION", "DatasetConfig", "SplitGroup", "PlannedSample", "plan_dataset", "build_dataset",
           "side_by_side"]

DATASET_SCHEMA_VERSION = 2
"""2: entries carry ``shown`` (the shown frames' facts), ``descriptions`` and ``frame_oracle``."""


@dataclass
class DatasetConfig:
    """What to build; the defaults are the CPU preset's dataset part."""

    pairs_per_task: int = 40
    """Pairs per task in the train/test splits and in the per-task sets (paper: 1500)."""
    hard_pairs_per_task: int = 15
    """Pairs per task in the hard sets (Hard Test, button-press (hard))."""
    test_pairs_per_task: int | None = None
    """Pairs per task in the test split (``None``: ``pairs_per_task``); Table 1's Test column wants >= 300 non-tie."""
    segment_length: int | None = None
    """Env steps per segment; ``None`` compares whole episodes."""
    frame_stride: int = 5
    """Steps between candidate frames of a segment; a multiple of the store's frame stride."""
    num_frames: int = 8
    """Frames per segment shown to the critic, evenly spaced over the candidates."""
    hard_fraction: float = 0.3
    """Share of each test task's episodes reserved for the Hard Test split."""
    per_task_fraction: float = 0.3
    """Share of a per-task set's task episodes reserved for that set."""
    per_task_sets: tuple[str, ...] = ("plate-slide-side", "button-press-topdown-wall", "button-press-hard")
    """Table 1's per-task sets; a ``-hard`` suffix makes a hard-pairs set."""
    train_tasks: tuple[str, ...] = TRAIN_TASKS
    test_tasks: tuple[str, ...] = TEST_TASKS
    rule: PreferenceRule = field(default_factory=PreferenceRule)
    analysis_style: str = "grounded"
    """``grounded`` (what the shown frames can show) or ``simulator`` (god's-eye figures), see
    :data:`~rlaif.data.templates.ANALYSIS_STYLES`."""
    verdict_first: bool = False
    """The critique states its verdict first, then its analysis (``[X_e, X_a]``, with instructions that ask for
    it); ``False``: the paper's chain of thought, the analysis then the verdict."""
    train_sources: tuple[str, ...] | None = None
    """Only episodes of these sources (:func:`~rlaif.collect.episode_source`: ``graded``, ``snapshots``, ...) in
    the ``train`` split; ``None``: every episode. The other splits keep every source, so designs that differ in
    their training trajectories are scored on the same pairs."""
    seed: int = 0
    write_videos: bool = True
    """Write one mp4 per sample (the LLaVA media); the frame bank is always written."""
    video_scale: int = 2
    chunk_size: int = 256
    """Segments per frame-bank chunk."""

    def __post_init__(self) -> None:
        if self.analysis_style not in ANALYSIS_STYLES:
            raise ValueError(f"analysis_style must be one of {ANALYSIS_STYLES}, got {self.analysis_style!r}")
        if self.train_sources is not None:
            self.train_sources = tuple(self.train_sources)
            if not self.train_sources:
                raise ValueError("train_sources must name at least one source (None: every episode)")

    def fingerprint(self) -> str:
        fields = asdict(self)
        # the defaults of fields added later: a build made before they existed still resumes
        if fields["train_sources"] is None:
            del fields["train_sources"]
        if not fields["verdict_first"]:
            del fields["verdict_first"]
        data = json.dumps(_jsonable(fields), sort_keys=True)
        return hashlib.sha256(data.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class SplitGroup:
    name: str
    task: str
    episode_ids: tuple[str, ...]
    hard: bool


@dataclass
class PlannedSample:
    id: str
    split: str
    task: str
    segments: tuple[int, int]
    episodes: tuple[str, str]
    sources: tuple[str, str]
    starts: tuple[int, int]
    length: tuple[int, int]
    outcomes: tuple[SegmentOutcome, SegmentOutcome]
    shown: tuple[ShownFrames, ShownFrames]
    descriptions: tuple[str, str]
    preference: float
    reason: str
    hard: bool
    video_first: bool
    template_ids: dict[str, int]
    conversations: list[dict[str, str]]
    question: str
    instruction: str
    analysis: str
    evaluation: str

    def record(self, video: str | None) -> dict[str, Any]:
        return {
            "id": self.id,
            "split": self.split,
            "task": self.task,
            "video": video,
            "segments": list(self.segments),
            "episodes": list(self.episodes),
            "sources": list(self.sources),
            "starts": list(self.starts),
            "length": list(self.length),
            "preference": self.preference,
            "verdict": preference_to_verdict(self.preference),
            "reason": self.reason,
            "hard": self.hard,
            "video_first": self.video_first,
            "template_ids": self.template_ids,
            "question": self.question,
            "instruction": self.instruction,
            "analysis": self.analysis,
            "evaluation": self.evaluation,
            "outcomes": [self.outcomes[0].to_dict(), self.outcomes[1].to_dict()],
            "shown": [self.shown[0].to_dict(), self.shown[1].to_dict()],
            "descriptions": list(self.descriptions),
            "frame_oracle": preference_to_verdict(frame_oracle(*self.shown)),
            "conversations": self.conversations,
        }


def _rng(seed: int, *keys: object) -> random.Random:
    digest = hashlib.sha256(json.dumps([seed, *map(str, keys)]).encode()).digest()
    return random.Random(int.from_bytes(digest[:8], "little"))


def _groups(store: TrajectoryStore, config: DatasetConfig, metas: list) -> list[SplitGroup]:
    by_task: dict[str, list[str]] = defaultdict(list)
    sources = {}
    for meta in metas:
        by_task[meta.task].append(meta.episode_id)
        sources[meta.episode_id] = episode_source(meta.policy)
    per_task = {s[: -len("-hard")] if s.endswith("-hard") else s: s for s in config.per_task_sets}
    for name in per_task:
        get_task(name)
    groups: list[SplitGroup] = []
    for task in list(config.train_tasks) + list(config.test_tasks):
        task = get_task(task).name
        ids = sorted(by_task.get(task, []))
        _rng(config.seed, "episodes", task).shuffle(ids)
        base = "train" if task in config.train_tasks else "test"
        parts: list[tuple[str, float, bool]] = []
        if task in per_task:
            parts.append((per_task[task], config.per_task_fraction, per_task[task].endswith("-hard")))
        if base == "test":
            parts.append(("hard_test", config.hard_fraction, True))
        start = 0
        for name, frac, hard in parts:
            n = max(2, int(round(frac * len(ids))))
            groups.append(SplitGroup(name, task, tuple(ids[start:start + n]), hard))
            start += n
        rest = ids[start:]
        if base == "train" and config.train_sources is not None:
            rest = [i for i in rest if sources[i] in config.train_sources]
        groups.append(SplitGroup(base, task, tuple(rest), False))
    for g in groups:
        if len(g.episode_ids) < 2:
            have = len(by_task.get(g.task, []))
            only = (f" of the sources {', '.join(config.train_sources)}" if g.name == "train" and
                    config.train_sources is not None else "")
            raise ValueError(
                f"task {g.task!r} has {have} episodes in the store at {store.root}, too few to give split "
                f"{g.name!r} two episodes{only} of its own; collect more episodes (rlaif collect --episodes-per-task N)"
            )
    return groups


def _segment_frames(frame_steps: np.ndarray, start: int, length: int, config: DatasetConfig, store_stride: int) -> np.ndarray:
    """Indices (into the stored frames) of the ``num_frames`` frames shown for a segment."""
    wanted = np.arange(start, start + length + 1, config.frame_stride)
    pos = np.searchsorted(frame_steps, wanted)
    ok = (pos < len(frame_steps)) & (frame_steps[np.minimum(pos, len(frame_steps) - 1)] == wanted)
    candidates = pos[ok]
    if len(candidates) < config.num_frames:
        raise ValueError(
            f"a segment of {length} steps has {len(candidates)} stored frames at stride {config.frame_stride} "
            f"(store stride {store_stride}); num_frames={config.num_frames} needs a longer segment or smaller stride"
        )
    return candidates[np.linspace(0, len(candidates) - 1, config.num_frames).round().astype(int)]


def plan_dataset(store: TrajectoryStore, config: DatasetConfig) -> tuple[list[PlannedSample], list[tuple[str, np.ndarray]], dict[str, Any]]:
    """The deterministic plan: samples, the segment table ``(episode_id, frame indices)``, and stats."""
    store_stride = int(store.settings["frame_stride"])
    if config.frame_stride % store_stride:
        raise ValueError(f"frame_stride={config.frame_stride} must be a multiple of the store's {store_stride}")
    metas = store.metas()
    sources = {m.episode_id: episode_source(m.policy) for m in metas}
    groups = _groups(store, config, metas)
    episodes: dict[str, Any] = {}

    def episode(eid: str):
        if eid not in episodes:
            ep = store.load(eid)
            episodes[eid] = (ep["steps"].to_tensordict(), ep["frames", "step"].numpy())
        return episodes[eid]

    segment_index: dict[tuple[str, int, int], int] = {}
    segments: list[tuple[str, np.ndarray]] = []
    samples: list[PlannedSample] = []
    shortfall: dict[str, int] = {}
    counters: Counter = Counter()

    for g in groups:
        need = config.hard_pairs_per_task if g.hard else config.pairs_per_task
        if g.name == "test" and config.test_pairs_per_task is not None:
            need = config.test_pairs_per_task
        rng = _rng(config.seed, "pairs", g.name, g.task)
        seen: set = set()
        found = 0
        tries = 0
        max_tries = 200 * need
        while found < need and tries < max_tries:
            tries += 1
            ea, eb = rng.sample(g.episode_ids, 2)
            picks = []
            for eid in (ea, eb):
                steps, frame_steps = episode(eid)
                total = steps.shape[0]
                length = total if config.segment_length is None else config.segment_length
                if length > total:
                    raise ValueError(f"segment_length={length} exceeds episode {eid}'s {total} steps")
                slots = (total - length) // config.frame_stride
                start = 0 if config.segment_length is None else rng.randint(0, slots) * config.frame_stride
                picks.append((eid, start, length, steps, frame_steps))
            key = tuple((p[0], p[1]) for p in picks)
            if key in seen:
                continue
            outcomes = tuple(segment_outcome(p[3], p[1], p[1] + p[2]) for p in picks)
            shown_idx = [_segment_frames(p[4], p[1], p[2], config, store_stride) for p in picks]
            shown = tuple(shown_frames(p[3], p[1], p[4][idx]) for p, idx in zip(picks, shown_idx))
            cmp = compare_outcomes(outcomes[0], outcomes[1], config.rule)
            if g.hard and not cmp.hard:
                continue
            seen.add(key)
            found += 1
            seg_ids = []
            for (eid, start, length, _steps, _frame_steps), idx in zip(picks, shown_idx):
                skey = (eid, start, length)
                if skey not in segment_index:
                    segment_index[skey] = len(segments)
                    segments.append((eid, idx))
                seg_ids.append(segment_index[skey])
            sample_rng = _rng(config.seed, "text", g.name, g.task, found)
            ids: dict[str, int] = {}
            goal = get_task(g.task).goal
            question = render_question(goal, sample_rng, ids)
            instruction = render_instruction(sample_rng, ids, config.verdict_first)
            d1, d2, comparison = analysis_parts(config.analysis_style, outcomes, cmp, sample_rng, ids,
                                                task=get_task(g.task), shown=shown)
            analysis = " ".join([d1, d2, comparison])
            evaluation = render_evaluation(cmp, sample_rng, ids)
            video_first = sample_rng.random() < 0.5
            counters[g.name] += 1
            samples.append(PlannedSample(
                id=f"{g.name}-{g.task}-{found - 1:05d}", split=g.name, task=g.task,
                segments=(seg_ids[0], seg_ids[1]), episodes=(picks[0][0], picks[1][0]),
                sources=(sources[picks[0][0]], sources[picks[1][0]]),
                starts=(picks[0][1], picks[1][1]), length=(picks[0][2], picks[1][2]), outcomes=outcomes,
                shown=shown, descriptions=(d1, d2),
                preference=cmp.preference, reason=cmp.reason, hard=cmp.hard, video_first=video_first,
                template_ids=ids, conversations=build_turns(question, instruction, analysis, evaluation, video_first,
                                                           config.verdict_first),
                question=question, instruction=instruction, analysis=analysis, evaluation=evaluation,
            ))
        if found < need:
            shortfall[f"{g.name}/{g.task}"] = need - found
    split_episodes = defaultdict(set)
    for g in groups:
        split_episodes[g.name].update(g.episode_ids)
    stats = {"shortfall": shortfall, "split_episodes": {k: sorted(v) for k, v in split_episodes.items()}}
    return samples, segments, stats


def side_by_side(frames_a: np.ndarray, frames_b: np.ndarray, gap: int = 4) -> np.ndarray:
    """``[K, 3, H, W]`` x 2 -> ``[K, 3, H, 2W + gap]`` with a white separator (trajectory 1 left)."""
    k, c, h, _w = frames_a.shape
    sep = np.full((k, c, h, gap), 255, dtype=np.uint8)
    return np.concatenate([frames_a, sep, frames_b], axis=-1)


def _atomic_save_npy(path: Path, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array)
    atomic_write_bytes(path, buf.getvalue())


def build_dataset(store_root: str | os.PathLike, out: str | os.PathLike, config: DatasetConfig = DatasetConfig(), *,
                  progress: bool = True, overwrite: bool = False) -> dict[str, Any]:
    """Build (or resume building) the dataset at ``out`` from the store at ``store_root``; return the card."""
    from rlaif.data.card import make_card, write_card  # local: the card module imports matplotlib
    from rlaif.utils.video import write_video

    store = TrajectoryStore(store_root)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    build_file = out / ".build.json"
    fingerprint = {"config": config.fingerprint(), "store": sorted(store.episode_ids()), "settings": store.settings}
    if build_file.exists() and json.loads(build_file.read_text()) != fingerprint:
        if not overwrite:
            raise ValueError(
                f"{out} holds a build of another config or store; use another directory or overwrite=True "
                "(rlaif dataset --overwrite)"
            )
        import shutil

        # The dataset's own files only: a store collected into OUT (``rlaif dataset`` puts it at
        # OUT/trajectories) is this build's input and is kept.
        keep = Path(store_root).resolve()
        for child in out.iterdir():
            if keep == child.resolve() or keep.is_relative_to(child.resolve()):
                continue
            shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
    atomic_write_text(build_file, json.dumps(fingerprint))

    samples, segments, stats = plan_dataset(store, config)
    chunk_dir = out / "frames"
    chunk_dir.mkdir(exist_ok=True)
    n_chunks = (len(segments) + config.chunk_size - 1) // config.chunk_size
    bar = tqdm(total=n_chunks + (len(samples) if config.write_videos else 0), desc="dataset", unit="item",
               disable=not progress)
    loaded: dict[str, np.ndarray] = {}

    def frames_of(eid: str) -> np.ndarray:
        if eid not in loaded:
            if len(loaded) > 64:
                loaded.clear()
            loaded[eid] = store.load(eid)["frames", "pixels"].numpy()
        return loaded[eid]

    for c in range(n_chunks):
        path = chunk_dir / f"chunk_{c:05d}.npy"
        if not path.exists():
            part = segments[c * config.chunk_size:(c + 1) * config.chunk_size]
            _atomic_save_npy(path, np.stack([frames_of(eid)[idx] for eid, idx in part]))
        bar.update(1)

    bank = _FrameBank(chunk_dir, config.chunk_size, n_chunks)
    records: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for s in samples:
        video = None
        if config.write_videos:
            video = f"videos/{s.split}/{s.id}.mp4"
            path = out / video
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(path.stem + ".tmp.mp4")
                write_video(tmp, side_by_side(bank[s.segments[0]], bank[s.segments[1]]), fps=4, scale=config.video_scale)
                os.replace(tmp, path)
            bar.update(1)
        records[s.split].append(s.record(video))
    bar.close()

    for split, recs in records.items():
        atomic_write_text(out / f"{split}.json", json.dumps(recs, indent=1))
    frame_shape = list(bank[0].shape) if len(segments) else []
    manifest = {
        "schema": DATASET_SCHEMA_VERSION,
        "splits": sorted(records),
        "num_segments": len(segments),
        "chunk_size": config.chunk_size,
        "num_chunks": n_chunks,
        "frames_dir": "frames",
        "segment_frames_shape": frame_shape,
        "config": _jsonable(asdict(config)),
        "store": {"root": str(Path(store_root).resolve()), "settings": store.settings},
        "shortfall": stats["shortfall"],
    }
    card = make_card(samples, manifest, stats)
    write_card(out, card, samples, bank)
    atomic_write_text(out / "dataset.json", json.dumps(manifest, indent=2))
    return card


class _FrameBank:
    """Read access to the frame chunks by global segment index (memory-mapped)."""

    def __init__(self, chunk_dir: Path, chunk_size: int, n_chunks: int) -> None:
        self.chunk_size = chunk_size
        self.chunks = [np.load(chunk_dir / f"chunk_{c:05d}.npy", mmap_mode="r") for c in range(n_chunks)]

    def __getitem__(self, i: int) -> np.ndarray:
        return np.asarray(self.chunks[i // self.chunk_size][i % self.chunk_size])


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=lambda o: asdict(o) if hasattr(o, "__dataclass_fields__") else str(o)))
