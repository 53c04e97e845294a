"""The LeRobot v2.1 layout: per episode one parquet file and one mp4 per camera (host code).

Parquet columns are the non-video features of ``meta/info.json`` with the Arrow types Hugging Face
``datasets`` gives them (``float32[8]`` a fixed-size list, ``[1]`` features plain scalars); the
files carry ``datasets``' feature metadata, as LeRobot's own writer leaves it. Videos are mp4v
(MPEG-4 part 2, yuv420p), one frame per parquet row at 20 fps: OpenCV, PyAV and torchcodec
decode them.
"""
from __future__ import annotations

import json
import os
from typing import Any, Dict

import numpy as np

from ledger_jax.data import schema
from ledger_jax.data.dataset import Dataset, DatasetError

_ARROW = {"float32": "float32", "float64": "float64", "int64": "int64", "int32": "int32", "bool": "bool_",
          "string": "string"}


def arrow_schema(features: Dict[str, Dict[str, Any]]):
    """pyarrow schema of the parquet columns, with ``datasets``' feature metadata."""
    import pyarrow as pa
    fields, hf = [], {}
    for name in schema.parquet_columns(features):
        ft = features[name]
        base = getattr(pa, _ARROW[ft["dtype"]])()
        value = {"dtype": ft["dtype"], "_type": "Value"}
        if list(ft["shape"]) == [1]:
            fields.append(pa.field(name, base))
            hf[name] = value
        else:
            fields.append(pa.field(name, pa.list_(base, int(ft["shape"][0]))))
            hf[name] = {"feature": value, "length": int(ft["shape"][0]), "_type": "Sequence"}
    meta = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}
    return pa.schema(fields, metadata=meta)


def read_parquet(path: str, features: Dict[str, Dict[str, Any]]):  # host
    """pyarrow Table of one episode, its schema checked against the declared features."""
    import pyarrow.parquet as pq
    if not os.path.exists(path):
        raise DatasetError(f"{path}: missing parquet file")
    try:
        table = pq.read_table(path)
    except Exception as e:  # noqa: BLE001 - a corrupt file becomes a DatasetError naming it
        raise DatasetError(f"{path}: unreadable parquet file ({type(e).__name__}: {e})") from None
    want = arrow_schema(features)
    for f in want:
        if f.name not in table.schema.names:
            raise DatasetError(f"{path}: column {f.name!r} missing (declared in meta/info.json)")
        got = table.schema.field(f.name).type
        if got != f.type:
            raise DatasetError(f"{path}: column {f.name!r} is {got}, meta/info.json declares {f.type}")
    return table


def read_video(path: str, frames=None) -> np.ndarray:  # host
    """RGB u8[T, H, W, 3] of an mp4 (OpenCV), or only the frames at the indices ``frames``."""
    import cv2
    if not os.path.exists(path):
        raise DatasetError(f"{path}: missing video file")
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise DatasetError(f"{path}: OpenCV cannot open the video")
    want = None if frames is None else set(int(i) for i in np.asarray(frames).ravel())
    out, i = {}, 0
    try:
        while want is None or (want and i <= max(want)):
            ok, bgr = cap.read()
            if not ok:
                break
            if want is None or i in want:
                out[i] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            i += 1
    finally:
        cap.release()
    if want is None:
        return np.stack([out[k] for k in range(i)]) if i else np.zeros((0, 0, 0, 3), np.uint8)
    missing = sorted(want - set(out))
    if missing:
        raise DatasetError(f"{path}: frame {missing[0]} not in the video ({i} frames decoded)")
    return np.stack([out[int(k)] for k in np.asarray(frames).ravel()])


class LeRobotDataset(Dataset):
    format = "lerobot"

    def __init__(self, root, info):
        if info.get("codebase_version") != schema.CODEBASE_VERSION:
            raise DatasetError(f"{os.path.join(root, schema.INFO_PATH)}: codebase_version "
                               f"{info.get('codebase_version')!r}, this reader reads {schema.CODEBASE_VERSION!r}")
        super().__init__(root, info)

    def table(self, e: int):
        return read_parquet(os.path.join(self.root, schema.data_path(e)), self.info["features"])

    def _load(self, e):
        t = self.table(e)
        n = t.num_rows
        if n != self.episodes[e]["length"]:
            raise DatasetError(f"{schema.data_path(e)}: {n} rows, meta/episodes.jsonl says {self.episodes[e]['length']}")
        col = lambda k: t.column(k).combine_chunks()
        vec = lambda k: np.asarray(col(k).flatten(), np.float32).reshape(n, -1)
        return dict(state=vec("observation.state"), action=vec("action"),
                    is_demo=np.asarray(col("is_demo"), bool), subgoal=col("subgoal").to_pylist())

    def video(self, e: int, camera: str, frames=None) -> np.ndarray:
        return read_video(os.path.join(self.root, schema.video_path(e, camera)), frames)

    def images(self, samples, memory_index):
        """# host: decoded mp4 frames (slow: every video is read from its start)."""
        samples = np.asarray(samples, np.int64).reshape(-1, 2)
        memory_index = np.asarray(memory_index, np.int64).reshape(len(samples), -1)
        front = [self.video(e, "front", np.concatenate([[t], memory_index[i]])) for i, (e, t) in enumerate(samples)]
        wrist = [self.video(e, "wrist", [t])[0] for e, t in samples]
        return dict(front=np.stack([f[0] for f in front]), wrist=np.stack(wrist),
                    memory=np.stack([f[1:] for f in front]))
