"""Reading the instruction dataset: a validating ``torch.utils.data.Dataset`` of TensorDicts."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from rlaif.data.builder import DATASET_SCHEMA_VERSION
from rlaif.data.outcome import preference_to_verdict
from rlaif.data.templates import VIDEO_TOKEN

__all__ = ["DatasetError", "InstructionDataset", "collate"]

_REQUIRED = {
    "id": str, "task": str, "segments": list, "preference": (int, float), "verdict": int, "hard": bool,
    "conversations": list, "question": str, "instruction": str, "analysis": str, "evaluation": str,
}


class DatasetError(ValueError):
    """A dataset file or entry is malformed; the message names the file and the entry."""


def _inside(root: Path, rel: str, where: str) -> Path:
    if not isinstance(rel, str) or not rel:
        raise DatasetError(f"{where}: media path must be a non-empty relative path, got {rel!r}")
    if os.path.isabs(rel):
        raise DatasetError(f"{where}: media path {rel!r} is absolute; paths must be relative to the dataset root")
    path = (root / rel).resolve()
    if not path.is_relative_to(root.resolve()):
        raise DatasetError(f"{where}: media path {rel!r} escapes the dataset root {root}")
    return path


class InstructionDataset(torch.utils.data.Dataset):
    """One split of a dataset built by :func:`rlaif.data.build_dataset`.

    Each item is a TensorDict (batch size ``[]``) with ``frames`` uint8
    ``[2, K, 3, H, W]`` (trajectory 1 then 2), ``preference`` float32 (1.0 =
    trajectory 2 better, 0.0 = trajectory 1, 0.5 = comparable), ``verdict``
    int64 (2 / 1 / 0), ``hard`` bool, and the text fields ``id``, ``task``,
    ``prompt`` (the human turn, with ``<video>``), ``answer`` (the gpt turn),
    ``question``, ``instruction``, ``analysis``, ``evaluation`` as non-tensor
    data. Batch items with :func:`collate`.

    Everything is validated on opening, and errors name the file and entry:
    the schema version, malformed JSON, missing fields, conversation shape,
    media paths that are absolute or escape the root, missing or truncated
    frame chunks and videos (videos are fully decoded only by :meth:`verify`).

    Args:
        root: the dataset directory (with ``dataset.json``).
        split: ``"train"``, ``"test"``, ``"hard_test"`` or a per-task set name.

    Keyword Args:
        check_videos: check that every sample's mp4 exists and is non-empty.

    Examples:
        >>> ds = InstructionDataset("runs/dataset", "train")    # doctest: +SKIP
        >>> ds[0]["frames"].shape                               # doctest: +SKIP
        torch.Size([2, 8, 3, 64, 64])
    """

    def __init__(self, root: str | os.PathLike, split: str, *, check_videos: bool = True) -> None:
        self.root = Path(root)
        manifest_path = self.root / "dataset.json"
        if not manifest_path.exists():
            raise DatasetError(f"{self.root} is not a finished dataset: {manifest_path.name} is missing "
                               "(build it with `rlaif dataset`, or resume the interrupted build)")
        self.manifest = self._read_json(manifest_path, dict)
        schema = self.manifest.get("schema")
        if schema != DATASET_SCHEMA_VERSION:
            raise DatasetError(f"{manifest_path}: schema {schema!r}, but this rlaif reads schema "
                               f"{DATASET_SCHEMA_VERSION}; rebuild the dataset")
        splits = self.manifest.get("splits", [])
        if split not in splits:
            raise DatasetError(f"{manifest_path}: no split {split!r}; this dataset has {splits}")
        self.split = split
        self.split_path = self.root / f"{split}.json"
        if not self.split_path.exists():
            raise DatasetError(f"{self.split_path} is missing although {manifest_path.name} lists split {split!r}")
        self.entries = self._read_json(self.split_path, list)
        self._chunks = self._open_chunks()
        n_segments = int(self.manifest["num_segments"])
        for i, entry in enumerate(self.entries):
            self._check_entry(i, entry, n_segments, check_videos)

    # ---------------------------------------------------------- validation
    @staticmethod
    def _read_json(path: Path, kind: type):
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{path}: malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None
        except OSError as exc:
            raise DatasetError(f"{path}: cannot be read ({exc})") from None
        if not isinstance(data, kind):
            raise DatasetError(f"{path}: expected a JSON {kind.__name__}, got {type(data).__name__}")
        return data

    def _open_chunks(self) -> list[np.ndarray]:
        frames_dir = _inside(self.root, self.manifest.get("frames_dir", "frames"), str(self.root / "dataset.json"))
        shape = tuple(self.manifest["segment_frames_shape"])
        chunks = []
        for c in range(int(self.manifest["num_chunks"])):
            path = frames_dir / f"chunk_{c:05d}.npy"
            if not path.exists():
                raise DatasetError(f"{path}: frame chunk {c} is missing")
            try:
                arr = np.load(path, mmap_mode="r")
            except (ValueError, OSError, EOFError) as exc:
                raise DatasetError(f"{path}: frame chunk {c} is truncated or corrupt ({exc})") from None
            if arr.dtype != np.uint8 or tuple(arr.shape[1:]) != shape:
                raise DatasetError(f"{path}: expected uint8 frames of shape [n, {shape}], got {arr.dtype} {arr.shape}")
            chunks.append(arr)
        return chunks

    def _check_entry(self, i: int, entry: Any, n_segments: int, check_videos: bool) -> None:
        where = f"{self.split_path} entry {i}"
        if not isinstance(entry, dict):
            raise DatasetError(f"{where}: expected an object, got {type(entry).__name__}")
        where = f"{self.split_path} entry {i} (id {entry.get('id')!r})"
        for key, kind in _REQUIRED.items():
            if key not in entry:
                raise DatasetError(f"{where}: missing field {key!r}")
            if not isinstance(entry[key], kind):
                raise DatasetError(f"{where}: field {key!r} has type {type(entry[key]).__name__}")
        segs = entry["segments"]
        if len(segs) != 2 or not all(isinstance(s, int) and 0 <= s < n_segments for s in segs):
            raise DatasetError(f"{where}: 'segments' must be two indices in [0, {n_segments}), got {segs!r}")
        conv = entry["conversations"]
        if (len(conv) != 2 or not all(isinstance(t, dict) and isinstance(t.get("value"), str) for t in conv)
                or [t.get("from") for t in conv] != ["human", "gpt"]):
            raise DatasetError(f"{where}: 'conversations' must be one human turn then one gpt turn")
        if conv[0]["value"].count(VIDEO_TOKEN) != 1:
            raise DatasetError(f"{where}: the human turn must contain {VIDEO_TOKEN!r} exactly once")
        if entry["preference"] not in (0.0, 0.5, 1.0) or entry["verdict"] not in (0, 1, 2):
            raise DatasetError(f"{where}: preference {entry['preference']!r} / verdict {entry['verdict']!r} invalid")
        if preference_to_verdict(float(entry["preference"])) != entry["verdict"]:
            raise DatasetError(f"{where}: preference {entry['preference']} disagrees with verdict {entry['verdict']}")
        video = entry.get("video")
        if video is not None:
            path = _inside(self.root, video, where)
            if check_videos and (not path.exists() or path.stat().st_size == 0):
                raise DatasetError(f"{where}: video {video!r} is missing or empty")

    def verify(self) -> None:
        """Decode every video and check its frame count (slow; the constructor's checks are cheap)."""
        import cv2

        k = int(self.manifest["segment_frames_shape"][0])
        for i, entry in enumerate(self.entries):
            if entry.get("video") is None:
                continue
            path = _inside(self.root, entry["video"], f"{self.split_path} entry {i}")
            cap = cv2.VideoCapture(str(path))
            n, ok = 0, True
            while ok:
                ok, _ = cap.read()
                n += int(ok)
            cap.release()
            if n != k:
                raise DatasetError(f"{self.split_path} entry {i} (id {entry['id']!r}): video {entry['video']!r} "
                                   f"has {n} readable frames, expected {k} (truncated or corrupt)")

    # ------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self.entries)

    def segment_frames(self, index: int) -> np.ndarray:
        size = int(self.manifest["chunk_size"])
        return np.asarray(self._chunks[index // size][index % size])

    def __getitem__(self, i: int) -> TensorDict:
        entry = self.entries[i]
        frames = np.stack([self.segment_frames(s) for s in entry["segments"]])
        td = TensorDict(
            {
                "frames": torch.from_numpy(frames),
                "preference": torch.tensor(float(entry["preference"]), dtype=torch.float32),
                "verdict": torch.tensor(int(entry["verdict"]), dtype=torch.int64),
                "hard": torch.tensor(bool(entry["hard"])),
            },
            batch_size=[],
        )
        for key in ("id", "task", "question", "instruction", "analysis", "evaluation"):
            td.set_non_tensor(key, entry[key])
        td.set_non_tensor("prompt", entry["conversations"][0]["value"])
        td.set_non_tensor("answer", entry["conversations"][1]["value"])
        return td


def collate(items: list[TensorDict]) -> TensorDict:
    """Stack dataset items into a batch (text fields become lists)."""
    return torch.stack(items)
