"""A replay buffer that stores each frame once and rebuilds frame stacks and n-step returns at sample time.

DrQ-v2's replay stores the stacked observation (3 frames) of every step; a
TorchRL buffer of transitions would store the stack twice (``pixels`` and
``("next", "pixels")``). :class:`FrameReplay` stores one *row* per frame on a
``TensorDictReplayBuffer`` backed by ``LazyMemmapStorage``: the frame, the
state vector, and the action / reward / flags of the transition that arrived
at it (an episode's first row has ``first=True`` and no incoming transition).
At sample time it gathers ``stack`` consecutive frames (repeating the first
frame of the episode near its start, as ``CatFrames`` / ``FrameStack`` do)
and sums the n-step return from the stored per-step rewards, so changing the
rewards (:meth:`FrameReplay.relabel`, e.g. after the reward model changed)
changes every later sample.

n-step returns stop at the episode's end: after a termination the target does
not bootstrap (``discount = 0``); after a truncation (time limit, or an
episode cut by a resumed run) it bootstraps from the last frame with
``gamma ** k`` for the ``k < n`` steps taken.

Several env workers write interleaved trajectories: each worker is a
*stream* with its own buffer, so an episode's rows stay contiguous.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

__all__ = ["FrameReplay", "transitions_to_rows", "ROW_FLAGS"]

ROW_FLAGS = ("first", "terminated", "truncated")
"""Boolean ``[1]`` entries of every row."""


def transitions_to_rows(batch: TensorDictBase, *, frame_key: NestedKey | None = "pixels",
                        obs_keys: Sequence[NestedKey] = ("observation",),
                        extra_keys: Sequence[NestedKey] = ("env_reward", "success"),
                        step_key: NestedKey = "step_count") -> TensorDict:
    """Turn one stream's collector output ``[T]`` into replay rows (episode starts get an extra first row).

    A transition ``t`` whose ``step_key`` is 0 starts an episode: its root
    frame/state becomes a ``first`` row; every transition adds one row with its
    ``("next", ...)`` frame/state, ``action``, ``("next", "reward")``, the
    ``extra_keys`` read under ``"next"`` and ``terminated`` / ``truncated``.
    """
    if batch.ndim != 1:
        raise ValueError(f"transitions_to_rows takes one stream [T], got batch size {tuple(batch.shape)}")
    keys = ([frame_key] if frame_key is not None else []) + list(obs_keys)
    starts = batch.get(step_key).reshape(-1) == 0  # (T,)
    T, S = batch.shape[0], int(starts.sum())
    pos = torch.arange(T) + torch.cumsum(starts.long(), 0)  # row of each transition's next frame
    nxt = batch.get("next")
    rows = TensorDict(batch_size=[T + S])
    for k in keys:
        src = nxt.get(k)
        out = torch.zeros((T + S, *src.shape[1:]), dtype=src.dtype)
        out[pos] = src
        out[pos[starts] - 1] = batch.get(k)[starts]
        rows.set(k, out)
    action = batch.get("action")
    rows.set("action", torch.zeros((T + S, *action.shape[1:]), dtype=action.dtype))
    rows.get("action")[pos] = action
    for k in ("reward", *extra_keys):
        src = nxt.get(k)
        out = torch.zeros((T + S, *src.shape[1:]), dtype=torch.float32)
        out[pos] = src.float()
        rows.set(k, out)
    first = torch.zeros(T + S, 1, dtype=torch.bool)
    first[pos[starts] - 1] = True
    rows.set("first", first)
    for k in ("terminated", "truncated"):
        flag = torch.zeros(T + S, 1, dtype=torch.bool)
        flag[pos] = nxt.get(k).reshape(T, 1)
        rows.set(k, flag)
    # position of each row in its episode (to repeat the first frame near the start)
    step = torch.zeros(T + S, 1, dtype=torch.int32)
    step[pos] = (batch.get(step_key).reshape(T, 1) + 1).to(torch.int32)
    rows.set("step", step)
    return rows


class FrameReplay:
    """Frame-once replay with frame stacks and n-step returns built at sample time.

    Args:
        capacity: rows (frames) kept, over all streams.

    Keyword Args:
        streams: independent writers (env workers). Defaults to 1.
        frame_key: the frame entry (``None``: state only). Defaults to ``"pixels"``.
        obs_keys: further per-frame entries returned at ``key`` and ``("next", key)``.
        stack: frames per stacked observation. Defaults to 3.
        n_step: steps of the return. Defaults to 3.
        gamma: discount. Defaults to 0.99.
        scratch_dir: where the memmap files live (a temporary directory by default).

    Samples are TensorDicts ``[B]`` with ``frame_key`` (``[B, 3 * stack, H, W]``
    uint8) and ``obs_keys`` at the root and under ``"next"`` (the frame ``k``
    steps later), ``action``, ``("next", "reward")`` (the n-step return),
    ``discount`` (``gamma ** k``, 0 after a termination), ``("next", "terminated")``,
    ``("next", "done")`` and ``index`` (the sources' global row ids).

    Examples:
        >>> rb = FrameReplay(1000, stack=3, n_step=3)
        >>> rb.extend(rows)  # from transitions_to_rows(collector_batch)  # doctest: +SKIP
        >>> batch = rb.sample(256)  # doctest: +SKIP
    """

    def __init__(self, capacity: int, *, streams: int = 1, frame_key: NestedKey | None = "pixels",
                 obs_keys: Sequence[NestedKey] = ("observation",), stack: int = 3, n_step: int = 3,
                 gamma: float = 0.99, scratch_dir: str | Path | None = None) -> None:
        if capacity // streams < n_step + stack + 2:
            raise ValueError(f"capacity {capacity} is too small for {streams} streams, stack {stack}, n_step {n_step}")
        if stack < 1 or n_step < 1:
            raise ValueError(f"stack and n_step must be >= 1, got {stack}, {n_step}")
        self.capacity, self.streams = int(capacity), int(streams)
        self.stream_capacity = self.capacity // self.streams
        self.frame_key, self.obs_keys = frame_key, tuple(obs_keys)
        self.stack, self.n_step, self.gamma = int(stack), int(n_step), float(gamma)
        self._scratch = Path(scratch_dir) if scratch_dir is not None else Path(tempfile.mkdtemp(prefix="rlaif_replay_"))
        self.buffers = [
            TensorDictReplayBuffer(storage=LazyMemmapStorage(self.stream_capacity, scratch_dir=self._scratch / f"s{s}"))
            for s in range(self.streams)
        ]
        self.written = [0] * self.streams  # rows ever written per stream (absolute row ids)

    # --------------------------------------------------------------- writing
    def extend(self, rows: TensorDictBase, stream: int = 0) -> None:
        """Append rows (from :func:`transitions_to_rows`) to one stream."""
        if rows.numel() == 0:
            return
        # the ring writer's cursor must stay at written % capacity: write oversized inputs in chunks
        for chunk in rows.split(self.stream_capacity):
            self.buffers[stream].extend(chunk)
        self.written[stream] += rows.shape[0]

    def extend_batch(self, batch: TensorDictBase, **row_kwargs) -> int:
        """Write a collector batch ``[T]`` or ``[streams, T]``; returns the rows written."""
        batch = batch.reshape(1, -1) if batch.ndim == 1 else batch
        if batch.shape[0] != self.streams:
            raise ValueError(f"batch has {batch.shape[0]} streams, the replay {self.streams}")
        total = 0
        for s in range(self.streams):
            rows = transitions_to_rows(batch[s], frame_key=self.frame_key, obs_keys=self.obs_keys, **row_kwargs)
            self.extend(rows, s)
            total += rows.shape[0]
        return total

    def __len__(self) -> int:
        return sum(min(w, self.stream_capacity) for w in self.written)

    # -------------------------------------------------------------- sampling
    def _valid_range(self, s: int) -> tuple[int, int]:
        lo = max(0, self.written[s] - self.stream_capacity) + self.stack - 1
        hi = self.written[s] - 1 - self.n_step  # inclusive; a + n_step rows must exist
        return lo, hi

    def _get(self, s: int, absolute: torch.Tensor, keys: Sequence[NestedKey]) -> TensorDict:
        """Rows ``absolute`` (mod the capacity) of stream ``s``, reading only ``keys`` from the memmap."""
        storage = self.buffers[s].storage
        data = getattr(storage, "_storage", None)  # LazyMemmapStorage's TensorDict of memory maps
        if isinstance(data, TensorDictBase):
            # select, then index: the other entries (the frames above all) are not read; storage.get(idx) would
            # read every entry of the rows first (5 ms vs 0.1 ms for 256 rows of 64x64 frames)
            return data.select(*keys)[absolute % self.stream_capacity]
        return storage.get(absolute % self.stream_capacity).select(*keys)

    def sample(self, batch_size: int, generator: torch.Generator | None = None, *, frames: bool = True) -> TensorDict:
        """A batch of ``batch_size`` transitions (the class docstring's keys); ``frames=False`` leaves the frame
        entries out (an agent on state: only the reward reads the frames, and it was written at collection)."""
        ranges = [self._valid_range(s) for s in range(self.streams)]
        sizes = torch.tensor([max(0, hi - lo + 1) for lo, hi in ranges], dtype=torch.float64)
        if float(sizes.sum()) == 0:
            raise RuntimeError(f"FrameReplay.sample: not enough rows yet ({len(self)} stored; "
                               f"need more than stack - 1 + n_step = {self.stack - 1 + self.n_step} per stream)")
        which = torch.multinomial(sizes, batch_size, replacement=True, generator=generator)
        parts = []
        for s in range(self.streams):
            m = int((which == s).sum())
            if m:
                parts.append(self._sample_stream(s, m, *ranges[s], generator, frames=frames))
        return torch.cat(parts) if len(parts) > 1 else parts[0]

    def _sample_stream(self, s: int, m: int, lo: int, hi: int, generator, *, frames: bool = True) -> TensorDict:
        n, st = self.n_step, self.stack
        frames = [self.frame_key] if self.frame_key is not None and frames else []
        keys = [*frames, *self.obs_keys, "action", "reward", "terminated", "truncated", "first", "step"]
        # one read per sample: the window of rows src - (stack - 1) ... src + n covers the source's
        # stack, the n-step lookahead and the stack of the bootstrap frame.
        offsets = torch.arange(-(st - 1), n + 1)  # (W,)
        src = torch.randint(lo, hi + 1, (m,), generator=generator)
        win = self._get(s, (src.unsqueeze(1) + offsets).reshape(-1), keys).reshape(m, -1)
        for _ in range(100):  # a source needs a successor in its episode: redraw episode-final rows
            bad = win["first"][:, st, 0]
            if not bool(bad.any()):
                break
            redo = bad.nonzero().squeeze(1)
            src[redo] = torch.randint(lo, hi + 1, (redo.numel(),), generator=generator)
            fresh = self._get(s, (src[redo].unsqueeze(1) + offsets).reshape(-1), keys).reshape(-1, st + n)
            for key in keys:
                win.get(key)[redo] = fresh.get(key)
        else:
            raise RuntimeError("FrameReplay.sample could not find sources with a successor; is every episode 1 step?")
        look = win[:, st:]  # rows src + 1 ... src + n
        reward, term = look["reward"].squeeze(-1), look["terminated"].squeeze(-1)
        end = term | look["truncated"].squeeze(-1)
        first = look["first"].squeeze(-1)
        # step k counts while no earlier step ended the episode and row src + k does not start a new one
        alive = torch.ones(m, n, dtype=torch.bool)
        alive[:, 1:] = torch.cumprod((~end[:, :-1] & ~first[:, 1:]).long(), 1).bool()
        alive &= ~first
        k_eff = alive.sum(1)  # (m,), >= 1
        powers = self.gamma ** torch.arange(n, dtype=torch.float32)
        ret = (reward * powers * alive).sum(1, keepdim=True)
        terminated = (term & alive).any(1, keepdim=True)
        discount = (self.gamma ** k_eff.float()).unsqueeze(1) * (~terminated).float()
        out = TensorDict(batch_size=[m])
        out.set("action", look["action"][:, 0])
        out.set(("next", "reward"), ret)
        out.set("discount", discount)
        out.set(("next", "terminated"), terminated)
        out.set(("next", "done"), (end & alive).any(1, keepdim=True))
        out.set("index", src + s * (1 << 40))
        rows = torch.arange(m)
        step = win["step"].squeeze(-1).to(torch.long)  # (m, W)
        back = torch.arange(st - 1, -1, -1)  # stack - 1, ..., 0
        for prefix, col in (((), torch.full((m,), st - 1)), (("next",), st - 1 + k_eff)):
            cols = col.unsqueeze(1) - torch.minimum(back.unsqueeze(0), step[rows, col].unsqueeze(1))  # (m, stack)
            for k in frames:
                fr = win.get(k)[rows.unsqueeze(1), cols]  # (m, stack, C, H, W)
                out.set((*prefix, k), fr.flatten(1, 2))
            for k in self.obs_keys:
                out.set((*prefix, k), win.get(k)[rows, col])
        return out

    # -------------------------------------------------------- segment pairs
    def _segment_starts(self, s: int, length: int, window: int | None = None) -> torch.Tensor:
        """Absolute rows of stream ``s`` that start ``length`` consecutive transitions of one episode (within its
        latest ``window`` rows, when given)."""
        lo, hi = max(0, self.written[s] - self.stream_capacity), self.written[s]
        if window is not None:
            lo = max(lo, hi - int(window))
        if hi - lo < length:
            return torch.empty(0, dtype=torch.long)
        first = self._get(s, torch.arange(lo, hi), ["first"])["first"].reshape(-1).long()
        csum = torch.cat([torch.zeros(1, dtype=torch.long), first.cumsum(0)])
        # rows r .. r + length - 1 hold no episode start (every row is a transition of the same episode)
        ok = (csum[length:] - csum[:-length]) == 0
        return ok.nonzero().squeeze(1) + lo

    def sample_segments(self, num_pairs: int, length: int, generator: torch.Generator | None = None,
                        extra_keys: Sequence[NestedKey] = (), *, stride: int = 1,
                        reduce: dict | None = None, keys: Sequence[NestedKey] | None = None,
                        window: int | None = None) -> TensorDict:
        """``num_pairs`` pairs of ``length``-step segments of the stored episodes (PEBBLE's query candidates).

        Returns ``[N]`` with ``segment_0`` / ``segment_1`` (each ``[N, length // stride]``:
        the row reached at the end of every ``stride`` steps, its ``keys`` (default: ``frame_key``; any of
        the frame, the ``obs_keys`` and ``action``, the action that reached the row) at the segment's root,
        and ``extra_keys`` as stored by :meth:`extend_batch`, under ``"next"``,
        the layout :class:`~rlaif.reward.CriticLabeller` and
        :class:`~rlaif.reward.PreferenceLoss` read) and ``index`` ``[N, 2]``
        (each segment's first global row id). With ``stride > 1`` an extra key
        is reduced over each frame's ``stride`` steps by ``reduce[key]``:
        ``"max"``, ``"mean"`` or ``"last"`` (the default), as the trajectory
        store keeps god's-eye keys at its frame rate. The two segments of a pair
        are drawn independently (they may come from the same episode, as in PEBBLE). ``window``: draw only from
        each stream's latest ``window`` rows (PEBBLE queries the last ``max_size`` episodes).
        """
        keys = [self.frame_key] if keys is None else list(keys)
        stored = ([self.frame_key] if self.frame_key is not None else []) + [*self.obs_keys, "action"]
        missing = [k for k in keys if k is None or k not in stored]
        if missing or not keys:
            raise ValueError(f"sample_segments returns stored per-step entries ({stored}), not {missing or keys}; "
                             "a FrameReplay without a frame_key keeps no frames")
        if stride < 1 or length % stride:
            raise ValueError(f"the segment length {length} must be a positive multiple of the stride {stride}")
        reduce = dict(reduce or {})
        if window is not None and window < length:
            raise ValueError(f"the window ({window} rows) must hold one segment ({length} steps)")
        starts = [self._segment_starts(s, length, window) for s in range(self.streams)]
        sizes = torch.tensor([float(len(x)) for x in starts], dtype=torch.float64)
        if float(sizes.sum()) == 0:
            raise RuntimeError(f"FrameReplay.sample_segments: no episode has {length} stored transitions yet "
                               f"({len(self)} rows); query later or use shorter segments")
        frames_at = torch.arange(stride - 1, length, stride)
        n_frames = len(frames_at)
        segs = []
        for _ in range(2):
            which = torch.multinomial(sizes, num_pairs, replacement=True, generator=generator)
            out = TensorDict(batch_size=[num_pairs, n_frames])
            index = torch.zeros(num_pairs, dtype=torch.long)
            for s in range(self.streams):
                pick = (which == s).nonzero().squeeze(1)
                if not pick.numel():
                    continue
                src = starts[s][torch.randint(len(starts[s]), (pick.numel(),), generator=generator)]
                at = self._get(s, (src.unsqueeze(1) + frames_at).reshape(-1), keys)
                parts = {k: at.get(k).reshape(pick.numel(), n_frames, *at.get(k).shape[1:]) for k in keys}
                if extra_keys:
                    rows = self._get(s, (src.unsqueeze(1) + torch.arange(length)).reshape(-1), list(extra_keys))
                    for k in extra_keys:
                        v = rows.get(k).reshape(pick.numel(), n_frames, stride, *rows.get(k).shape[1:])
                        how = reduce.get(k, "last")
                        v = v.amax(2) if how == "max" else v.float().mean(2) if how == "mean" else v[:, :, -1]
                        parts[("next", *((k,) if isinstance(k, str) else k))] = v
                for k, v in parts.items():
                    if k not in out.keys(True):
                        out.set(k, torch.zeros(num_pairs, n_frames, *v.shape[2:], dtype=v.dtype))
                    out.get(k)[pick] = v
                index[pick] = src + s * (1 << 40)
            segs.append((out, index))
        return TensorDict({"segment_0": segs[0][0], "segment_1": segs[1][0],
                           "index": torch.stack([segs[0][1], segs[1][1]], 1)}, batch_size=[num_pairs])

    def rows(self, ids: torch.Tensor, keys: Sequence[NestedKey]) -> TensorDict:
        """The stored ``keys`` of the rows with global ids ``ids`` (any shape; the ids :meth:`sample` and
        :meth:`sample_segments` return as ``index``: ``stream << 40`` plus the stream's absolute row), shaped
        ``[*ids.shape]``, e.g. the simulator states of the frames a teacher is shown."""
        flat = ids.reshape(-1)
        streams, absolute = flat >> 40, flat & ((1 << 40) - 1)
        out = TensorDict(batch_size=[flat.numel()])
        for s in streams.unique().tolist():
            if not 0 <= s < self.streams:
                raise IndexError(f"rows: stream {s} in the ids; the replay has {self.streams}")
            pick = (streams == s).nonzero().squeeze(1)
            lo = max(0, self.written[s] - self.stream_capacity)
            if bool((absolute[pick] < lo).any() or (absolute[pick] >= self.written[s]).any()):
                raise IndexError(f"rows: ids outside the rows stream {s} holds ({lo} to {self.written[s] - 1})")
            got = self._get(s, absolute[pick], keys)
            for k in keys:
                v = got.get(k)
                if k not in out.keys(True):
                    out.set(k, torch.zeros(flat.numel(), *v.shape[1:], dtype=v.dtype))
                out.get(k)[pick] = v
        return out.reshape(*ids.shape)

    @torch.no_grad()
    def stored(self, key: NestedKey, *, max_rows: int | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Every stored row's ``key`` over all streams (e.g. the states, for a k-NN entropy estimate);
        ``max_rows`` draws that many rows uniformly without replacement instead."""
        if key not in ([self.frame_key] if self.frame_key is not None else []) + list(self.obs_keys):
            raise KeyError(f"the replay stores {self.frame_key!r} and {list(self.obs_keys)}, not {key!r}")
        sizes = [min(w, self.stream_capacity) for w in self.written]
        total = sum(sizes)
        if max_rows is not None and max_rows < total:
            pick = torch.randperm(total, generator=generator)[:max_rows].sort().values
        else:
            pick = torch.arange(total)
        parts, offset = [], 0
        for rb, n in zip(self.buffers, sizes):
            idx = pick[(pick >= offset) & (pick < offset + n)] - offset
            if idx.numel():
                parts.append(rb.storage.get(idx).get(key))
            offset += n
        if not parts:
            raise RuntimeError("FrameReplay.stored: the replay is empty")
        return torch.cat(parts)

    # ------------------------------------------------------------ relabelling
    @torch.no_grad()
    def relabel(self, reward_fn: Callable[[TensorDict], torch.Tensor], *, chunk: int = 1024) -> int:
        """Recompute every stored reward as ``reward_fn(rows)`` (``[N, 1]``) from the rows' frames / states and
        the actions that reached them.

        Row ``j`` holds the frame reached by its transition, so the reward of the
        next frame (what :class:`~rlaif.reward.RewardModelTransform` writes) is
        ``reward_fn`` of row ``j``. First rows keep reward 0. Returns the rows relabelled.
        """
        want = ([self.frame_key] if self.frame_key is not None else []) + list(self.obs_keys) + ["action", "first"]
        done = 0
        for s, rb in enumerate(self.buffers):
            n = min(self.written[s], self.stream_capacity)
            for start in range(0, n, chunk):
                idx = torch.arange(start, min(start + chunk, n))
                rows = rb.storage.get(idx).select(*want)
                r = reward_fn(rows).reshape(-1, 1).float()
                r = torch.where(rows["first"], torch.zeros_like(r), r)
                rb.storage.set(idx, TensorDict({"reward": r}, batch_size=[idx.numel()]))
                done += idx.numel()
        return done

    # -------------------------------------------------------- introspection
    def bytes_per_row(self) -> int:
        """Bytes of one stored row (all entries), from the storage itself."""
        for rb in self.buffers:
            if len(rb):
                row = rb.storage.get(torch.tensor([0]))
                return int(sum(v.element_size() * v[0].numel() for v in row.values(True, True)))
        raise RuntimeError("bytes_per_row: the buffer is empty")

    def frame_bytes(self) -> int:
        """Bytes of one stored frame (``frame_key``), 0 without frames."""
        if self.frame_key is None:
            return 0
        row = self.buffers[0].storage.get(torch.tensor([0]))
        v = row.get(self.frame_key)
        return int(v.element_size() * v[0].numel())

    # ---------------------------------------------------------- checkpoints
    def dumps(self, path: str | Path) -> None:
        """Write the whole buffer under ``path``: each stream's rows as ``stream_S.safetensors`` (in storage
        order) and ``replay.json`` (counters). No pickle: TorchRL's own ``ReplayBuffer.dumps`` writes a
        ``prefetch.pkl`` that its ``loads`` unpickles, which would let a tampered run directory run code."""
        from rlaif.utils.io import atomic_save_tensors, atomic_write_text

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for s, rb in enumerate(self.buffers):
            n = min(self.written[s], self.stream_capacity)
            if n:
                rows = rb.storage.get(torch.arange(n))
                atomic_save_tensors(path / f"stream_{s}.safetensors",
                                    {"/".join((k,) if isinstance(k, str) else k): v
                                     for k, v in rows.items(include_nested=True, leaves_only=True)})
        atomic_write_text(path / "replay.json", json.dumps({"written": self.written, "capacity": self.capacity,
                                                            "streams": self.streams, "format": "safetensors"}))

    def loads(self, path: str | Path) -> None:
        """Restore what :meth:`dumps` wrote (same capacity and streams); the stored rows keep their ring
        positions, so row ids and later writes continue exactly."""
        from safetensors.torch import load_file

        path = Path(path)
        meta = json.loads((path / "replay.json").read_text())
        if meta.get("format") != "safetensors":
            raise ValueError(f"{path}: a replay dump of an older rlaif (TorchRL's pickle-based format), which is "
                             "not loaded; start the run afresh")
        if meta["capacity"] != self.capacity or meta["streams"] != self.streams:
            raise ValueError(f"{path}: replay of capacity {meta['capacity']} x {meta['streams']} streams, "
                             f"this one {self.capacity} x {self.streams}")
        for s, rb in enumerate(self.buffers):
            written = int(meta["written"][s])
            if not written:
                continue
            try:
                flat = load_file(str(path / f"stream_{s}.safetensors"))
            except Exception as exc:  # safetensors' SafetensorError: truncated, or not a safetensors file
                raise ValueError(f"{path / f'stream_{s}.safetensors'} is unreadable ({exc})") from None
            n = next(iter(flat.values())).shape[0]
            rows = TensorDict(batch_size=[n])
            for k, v in flat.items():
                rows.set(tuple(k.split("/")), v)
            rb.empty()
            rb.extend(rows)  # storage positions 0 .. n-1, as they were
            rb.writer.load_state_dict({"_cursor": written % self.stream_capacity, "_write_count": written})
        self.written = [int(w) for w in meta["written"]]
