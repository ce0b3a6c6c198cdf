"""Writing frames people look at: mp4/WebM videos and labelled contact sheets (OpenCV)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

__all__ = ["to_hwc_uint8", "write_video", "write_png", "contact_sheet"]


def to_hwc_uint8(frames) -> np.ndarray:
    """``[..., 3, H, W]`` or ``[..., H, W, 3]`` uint8 tensor/array -> ``[..., H, W, 3]`` numpy."""
    arr = frames.detach().cpu().numpy() if isinstance(frames, torch.Tensor) else np.asarray(frames)
    if arr.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {arr.dtype}")
    if arr.shape[-1] != 3 and arr.shape[-3] == 3:
        arr = np.moveaxis(arr, -3, -1)
    if arr.shape[-1] != 3:
        raise ValueError(f"frames must have 3 colour channels first or last, got shape {arr.shape}")
    return np.ascontiguousarray(arr)


_CODECS = {".mp4": "mp4v", ".webm": "VP80"}  # VP8 WebM plays in every browser; OpenCV's mp4 is MPEG-4 part 2


def write_video(path: str | os.PathLike, frames, fps: float = 10.0, scale: int = 1) -> Path:
    """Write ``[T, 3, H, W]`` (or ``[T, H, W, 3]``) RGB uint8 frames as a video; the suffix picks the codec:
    ``.mp4`` (``mp4v``, for players) or ``.webm`` (VP8, for web pages such as ``rlaif report``'s)."""
    video = to_hwc_uint8(frames)
    if video.ndim != 4 or len(video) == 0:
        raise ValueError(f"expected a non-empty [T, H, W, 3] video, got shape {video.shape}")
    path = Path(path)
    if path.suffix.lower() not in _CODECS:
        raise ValueError(f"cannot write {path}: the suffix must be one of {sorted(_CODECS)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = video.shape[1] * scale, video.shape[2] * scale
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*_CODECS[path.suffix.lower()]), float(fps), (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open a {path.suffix} writer for {path}")
    try:
        for frame in video:
            if scale != 1:
                frame = cv2.resize(frame, (w, h), interpolation=cv2.INTER_NEAREST)
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path


def write_png(path: str | os.PathLike, image) -> Path:
    """Write one RGB uint8 image (``[3, H, W]`` or ``[H, W, 3]``) as PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(to_hwc_uint8(image), cv2.COLOR_RGB2BGR)):
        raise RuntimeError(f"OpenCV could not write {path}")
    return path


def contact_sheet(rows: Sequence[tuple[str, object]], *, columns: int = 8, scale: int = 2, label_height: int = 18) -> np.ndarray:
    """One image with a labelled row of evenly spaced frames per video.

    Args:
        rows: ``(label, frames)`` pairs, ``frames`` ``[T, 3, H, W]`` or ``[T, H, W, 3]`` uint8;
            all videos must share ``H`` and ``W``.
        columns: frames shown per row (evenly spaced from first to last).
        scale: nearest-neighbour upscaling of each frame.
        label_height: pixels above each row for its label.
    """
    if not rows:
        raise ValueError("contact_sheet needs at least one row")
    tiles = []
    for label, frames in rows:
        video = to_hwc_uint8(frames)
        idx = np.linspace(0, len(video) - 1, num=min(columns, len(video))).round().astype(int)
        h, w = video.shape[1] * scale, video.shape[2] * scale
        strip = np.full((h, w * columns, 3), 255, dtype=np.uint8)
        for j, i in enumerate(idx):
            strip[:, j * w:(j + 1) * w] = cv2.resize(video[i], (w, h), interpolation=cv2.INTER_NEAREST)
        header = np.full((label_height, w * columns, 3), 255, dtype=np.uint8)
        cv2.putText(header, str(label), (4, label_height - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([header, strip], axis=0))
    widths = {t.shape[1] for t in tiles}
    if len(widths) != 1:
        raise ValueError("all videos of a contact sheet must share one frame size")
    return np.concatenate(tiles, axis=0)
