"""A trajectory store on disk: one TensorDict memmap directory per episode.

Layout::

    ROOT/
      store.json                 schema version + the fixed recording settings
      episodes/<episode_id>/     TensorDict memmap of one episode, plus episode.json
      .partial/                  episodes being written (cleared on open)

An episode is a TensorDict with batch size ``[]`` holding

* ``steps`` (batch ``[T]``): TorchRL rollout layout at full rate, without
  pixels: ``observation``, ``action``, ``env_reward``, ``success``,
  ``("info", k)`` and the same under ``next`` with ``reward``/``done`` flags;
* ``frames`` (batch ``[F]``): ``pixels`` uint8 ``[F, 3, H, W]`` and ``step``
  int64 ``[F]``, the observation index of each frame (0 = after reset,
  ``t`` = after ``t`` steps), every ``frame_stride`` steps plus the last state.

Each episode is written into ``.partial/`` and moved into ``episodes/`` with one
atomic ``os.rename`` after its ``episode.json`` is on disk, so a reader never sees
a half-written episode and a killed writer loses at most the episode in flight.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

from tensordict import TensorDict, TensorDictBase

__all__ = ["STORE_SCHEMA_VERSION", "EpisodeMeta", "TrajectoryStore", "StoreMismatchError", "episode_source"]

STORE_SCHEMA_VERSION = 1


class StoreMismatchError(ValueError):
    """The store on disk was recorded with other settings than those asked for."""


@dataclass
class EpisodeMeta:
    """Per-episode metadata, saved as ``episode.json`` beside the arrays."""

    episode_id: str
    task: str
    seed: int
    policy: str
    quality: float | None
    num_steps: int
    success: bool
    first_success_step: int
    """Env step (1-based: 1 = after the first action) of the first success, -1 if never."""
    episode_return: float
    initial_obj_to_target: float
    final_obj_to_target: float
    frame_stride: int
    image_size: list[int]
    camera: str
    action_repeat: int

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "EpisodeMeta":
        return cls(**{k: data[k] for k in cls.__dataclass_fields__})


def episode_source(policy: str) -> str:
    """What kind of policy played an episode, from its ``EpisodeMeta.policy``: ``snapshots`` for
    ``snapshots:DIR`` (SAC policies saved during training), otherwise the policy's name (``graded``, or a factory's
    ``package.module:function``)."""
    return "snapshots" if policy.startswith("snapshots:") else policy


class TrajectoryStore:
    """Episodes of one recording setup (camera, image size, frame stride, action repeat).

    Args:
        root: the store directory (created if missing).

    Keyword Args:
        settings: the recording settings; when the store exists they must equal
            the stored ones (otherwise :class:`StoreMismatchError`). ``None``
            opens an existing store read-only as it is.

    Examples:
        >>> store = TrajectoryStore("/tmp/store", settings={"image_size": [64, 64]})
        >>> len(store)
        0
    """

    def __init__(self, root: str | os.PathLike, *, settings: dict[str, Any] | None = None) -> None:
        self.root = Path(root)
        self.episodes_dir = self.root / "episodes"
        self.partial_dir = self.root / ".partial"
        index = self.root / "store.json"
        if index.exists():
            try:
                header = json.loads(index.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"{index} is not valid JSON ({exc}); delete the store or fix the file") from exc
            if header.get("schema") != STORE_SCHEMA_VERSION:
                raise ValueError(
                    f"{index} has schema {header.get('schema')!r}; this rlaif reads schema {STORE_SCHEMA_VERSION}"
                )
            self.settings = header["settings"]
            if settings is not None and _jsonable(settings) != self.settings:
                diff = {
                    k: (self.settings.get(k), v) for k, v in _jsonable(settings).items() if self.settings.get(k) != v
                }
                raise StoreMismatchError(
                    f"the store at {self.root} was recorded with other settings (stored, asked): {diff}. "
                    "Use another output directory, or the stored settings."
                )
        else:
            if settings is None:
                raise FileNotFoundError(f"no trajectory store at {self.root} (missing store.json)")
            self.root.mkdir(parents=True, exist_ok=True)
            self.settings = _jsonable(settings)
            tmp = index.with_suffix(f".{uuid.uuid4().hex}.tmp")
            tmp.write_text(json.dumps({"schema": STORE_SCHEMA_VERSION, "settings": self.settings}, indent=2))
            os.replace(tmp, index)
        self.episodes_dir.mkdir(exist_ok=True)

    # --------------------------------------------------------------- writing
    def clear_partial(self) -> None:
        """Remove episodes left half-written by a killed writer."""
        shutil.rmtree(self.partial_dir, ignore_errors=True)

    def write(self, episode: TensorDictBase, meta: EpisodeMeta) -> Path:
        """Write one episode atomically; an existing ``episode_id`` is an error."""
        final = self.episodes_dir / meta.episode_id
        if final.exists():
            raise FileExistsError(f"episode {meta.episode_id!r} is already in the store at {self.root}")
        self.partial_dir.mkdir(exist_ok=True)
        tmp = self.partial_dir / f"{meta.episode_id}.{uuid.uuid4().hex}"
        episode.memmap(tmp)
        meta_path = tmp / "episode.json"
        with open(meta_path, "w") as f:
            json.dump(asdict(meta), f, indent=2)
            f.flush()
            os.fsync(f.fileno())
        os.rename(tmp, final)
        return final

    # --------------------------------------------------------------- reading
    def __contains__(self, episode_id: str) -> bool:
        return (self.episodes_dir / episode_id / "episode.json").exists()

    def episode_ids(self) -> list[str]:
        return sorted(p.name for p in self.episodes_dir.iterdir() if (p / "episode.json").exists())

    def __len__(self) -> int:
        return len(self.episode_ids())

    def meta(self, episode_id: str) -> EpisodeMeta:
        path = self.episodes_dir / episode_id / "episode.json"
        if not path.exists():
            raise KeyError(f"no episode {episode_id!r} in the store at {self.root}")
        try:
            return EpisodeMeta.from_json(json.loads(path.read_text()))
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"{path} is not a valid episode metadata file ({exc})") from exc

    def metas(self) -> list[EpisodeMeta]:
        return [self.meta(i) for i in self.episode_ids()]

    def load(self, episode_id: str) -> TensorDict:
        """The episode as a memory-mapped TensorDict (read lazily from disk)."""
        self.meta(episode_id)  # validates presence and metadata
        return TensorDict.load_memmap(self.episodes_dir / episode_id)

    def __iter__(self) -> Iterator[tuple[EpisodeMeta, TensorDict]]:
        for episode_id in self.episode_ids():
            yield self.meta(episode_id), self.load(episode_id)


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj))
