"""Host helpers (NumPy/OpenCV): annotated frames and MP4 export."""
from __future__ import annotations

import os
from typing import Sequence

import cv2
import numpy as np


def annotate(rgb, letters: Sequence[str], xy, valid=None, color=(255, 255, 255)) -> np.ndarray:  # host
    """Draw each tracked object's letter at its [x, y] pixel on a copy of ``rgb`` uint8[H, W, 3].

    ``xy`` [n, 2] float pixels (ledger order, column then row); ``valid`` [n] bool skips entries
    (e.g. objects out of view). Letters get a dark outline so they read on any background."""
    img = np.ascontiguousarray(np.asarray(rgb, np.uint8).copy())
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"annotate(rgb): expected uint8[H, W, 3], got shape {img.shape}")
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if len(letters) != len(xy):
        raise ValueError(f"annotate: {len(letters)} letters but {len(xy)} positions in xy")
    valid = np.ones(len(xy), bool) if valid is None else np.asarray(valid, bool)
    scale = img.shape[0] / 256 * 0.5
    thick = max(1, int(round(img.shape[0] / 256)))
    for letter, (x, y), ok in zip(letters, xy, valid):
        if not ok or not np.isfinite([x, y]).all():
            continue
        (tw, th), _ = cv2.getTextSize(str(letter), cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        org = (int(round(x - tw / 2)), int(round(y + th / 2)))
        cv2.putText(img, str(letter), org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
        cv2.putText(img, str(letter), org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)
    return img


def write_mp4(frames, path: str, fps: float = 20.0) -> str:  # host
    """Write RGB frames uint8[T, H, W, 3] to ``path`` (mp4v codec); returns the path."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] == 0:
        raise ValueError(f"write_mp4(frames): expected uint8[T>0, H, W, 3], got shape {frames.shape}")
    frames = frames.astype(np.uint8)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise OSError(f"write_mp4: OpenCV could not open a mp4v writer for {path}")
    try:
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path
