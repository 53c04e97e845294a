"""What a demonstration dataset holds: paths, features, per-frame conventions (writer and readers).

One folder, two formats sharing its ``meta/`` files:

    meta/info.json              fps, features (dtype, shape, names), totals, ``formats``
    meta/tasks.jsonl            {"task_index", "task"}: the instructions (LeRobot's tasks)
    meta/episodes.jsonl         {"episode_index", "tasks", "length"} + the engine's episode key
    meta/episodes_stats.jsonl   per-episode feature stats (LeRobot layout only)
    meta/record.json            the recorder's settings (``--resume`` must repeat them)
    meta/attempts.jsonl         every attempted (task, split, seed, index), kept or failed
    data/chunk-000/episode_000000.parquet                         (lerobot)
    videos/chunk-000/observation.images.front/episode_000000.mp4  (lerobot)
    states/chunk-000/episode_000000.npz                           (states)

Frame t of an episode is the state before control step t and the action sent in it; the first
``demo_length`` frames are the demonstration (Video* tasks), ``is_demo`` True. ``observation.state``
is the pi0.5 runner's robot state (7 joints + gripper aperture 0..0.08 m mapped to -1..1), the
action RoboMME's joint action (7 absolute joint targets + gripper -1 close / 1 open). Subgoal
``<y, x>`` are pixels of the 256x256 front camera whatever the dataset's resolution (the planner's
and the executor's convention).
"""
from __future__ import annotations

from typing import Any, Dict, List, Sequence

import numpy as np

CODEBASE_VERSION = "v2.1"
STATES_VERSION = "ledger_jax.states/1"
FORMATS = ("lerobot", "states")
FPS = 20
ROBOT_TYPE = "panda"
CHUNKS_SIZE = 1000
RESOLUTIONS = (224, 256)
CAMERAS = ("front", "wrist")
VIDEO_CODEC = "mp4v"
ACTION_HORIZON = 20          # actions per training sample (pi0.5's chunk)
MEMORY_FRAMES = 32           # frames the policy's frame memory samples

INFO_PATH = "meta/info.json"
TASKS_PATH = "meta/tasks.jsonl"
EPISODES_PATH = "meta/episodes.jsonl"
EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"
RECORD_PATH = "meta/record.json"
ATTEMPTS_PATH = "meta/attempts.jsonl"
COMMIT_PATH = "meta/commit.json"
NORM_STATS_PATH = "meta/norm_stats.json"
STAGING_DIR = ".staging"
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
STATES_PATH = "states/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.npz"

PROMPT = "Task: {instruction};\nCurrent Subgoal: {subgoal};\nAction: "
JOINT_NAMES = [f"joint_{i}" for i in range(1, 8)] + ["gripper"]

# per-frame arrays of a states episode (leading axis: the episode's frames; "P": its colour palette)
STATE_ARRAYS = {
    "xpos": ("float32", ("T", "bodies", 3)),        # poses of the bodies the renderer reads
    "xquat": ("float32", ("T", "bodies", 4)),
    "rgba_palette": ("float32", ("P", "ngeom", 4)),  # distinct per-geom colours the episode showed
    "rgba_index": ("int32", ("T",)),                 # palette row of each frame
    "state": ("float32", ("T", 8)),
    "action": ("float32", ("T", 8)),
    "sub_tid": ("int16", ("T",)),                    # envs.vocab template id, -1 empty, -2 home
    "sub_slots": ("int8", ("T", "slots")),           # envs.tasks.subgoal.SLOT_NAMES value indices
    "sub_yx": ("float32", ("T", 2, 2)),              # <y, x> of the coordinate slots
    "is_demo": ("bool", ("T",)),
    "flags": ("uint8", ("T",)),                      # policies.rollout.FLAG_BITS
}


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


def episode_chunk(episode_index: int) -> int:
    return int(episode_index) // CHUNKS_SIZE


def data_path(episode_index: int) -> str:
    return DATA_PATH.format(episode_chunk=episode_chunk(episode_index), episode_index=int(episode_index))


def video_path(episode_index: int, camera: str) -> str:
    return VIDEO_PATH.format(episode_chunk=episode_chunk(episode_index), video_key=video_key(camera),
                             episode_index=int(episode_index))


def states_path(episode_index: int) -> str:
    return STATES_PATH.format(episode_chunk=episode_chunk(episode_index), episode_index=int(episode_index))


def prompt(instruction: str, subgoal: str) -> str:
    """RoboMME's policy prompt (pi0.5's tokenizer adds the state before ``;\\nAction: ``)."""
    return PROMPT.format(instruction=instruction, subgoal=subgoal)


def lerobot_features(res: int) -> Dict[str, Dict[str, Any]]:
    """``meta/info.json`` features of the LeRobot layout (parquet columns + the two videos)."""
    video = lambda: {"dtype": "video", "shape": [res, res, 3], "names": ["height", "width", "channels"],
                     "info": {"video.fps": float(FPS), "video.height": res, "video.width": res, "video.channels": 3,
                              "video.codec": VIDEO_CODEC, "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                              "has_audio": False}}
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}
    return {
        video_key("front"): video(),
        video_key("wrist"): video(),
        "observation.state": {"dtype": "float32", "shape": [8], "names": list(JOINT_NAMES)},
        "action": {"dtype": "float32", "shape": [8], "names": list(JOINT_NAMES)},
        "subgoal": scalar("string"),
        "prompt": scalar("string"),
        "suite": scalar("string"),
        "is_demo": scalar("bool"),
        "timestamp": scalar("float32"),
        "frame_index": scalar("int64"),
        "episode_index": scalar("int64"),
        "index": scalar("int64"),
        "task_index": scalar("int64"),
    }


def parquet_columns(features: Dict[str, Dict[str, Any]]) -> List[str]:
    return [k for k, f in features.items() if f["dtype"] != "video"]


def state_features() -> Dict[str, Dict[str, Any]]:
    """``meta/info.json`` ``states_features``: the arrays of one states episode."""
    return {k: {"dtype": d, "shape": list(s)} for k, (d, s) in STATE_ARRAYS.items()}


def memory_index(t, n: int = MEMORY_FRAMES) -> np.ndarray:
    """int32[..., n]: the frame memory's ``np.linspace(0, t, n).astype(int)`` for each ``t``."""
    t = np.asarray(t)
    return np.linspace(np.zeros_like(t, np.float64), t.astype(np.float64), n, axis=-1).astype(np.int32)


def action_chunk(actions: np.ndarray, start: Sequence[int], horizon: int = ACTION_HORIZON):
    """(f32[B, horizon, 8], bool[B, horizon]) from one episode's actions [T, 8]: the chunk from each
    start, the last action repeated past the episode's end (``is_pad``)."""
    start = np.asarray(start, np.int64)
    idx = start[:, None] + np.arange(horizon)[None]
    pad = idx >= len(actions)
    return actions[np.minimum(idx, len(actions) - 1)], pad


_SENTENCES: Dict[tuple, str] = {}


def subgoal_text(tid: int, slots, yx) -> str:
    """# host: the subgoal sentence of one frame, ``<y, x>`` filled (rounded), "" for the empty subgoal
    and the demonstration robot's return home."""
    from envs.tasks import subgoal as sg
    tid = int(tid)
    if tid < 0:
        return ""
    key = (tid, tuple(int(v) for v in np.asarray(slots)), tuple(int(round(float(v))) for v in np.ravel(yx)))
    text = _SENTENCES.get(key)
    if text is None:
        sub = sg.SubgoalArray(tid=np.int32(tid), action=np.int32(0), yx=np.asarray(key[2], np.float32).reshape(2, 2),
                              n_coords=np.int32(0), slots=np.asarray(key[1], np.int32), obj=np.full((2,), -1, np.int32))
        text = _SENTENCES[key] = sg.sentence(sub)
    return text


def subgoal_texts(tid, slots, yx) -> List[str]:
    """# host: ``subgoal_text`` of every frame (tid [T], slots [T, S], yx [T, 2, 2])."""
    return [subgoal_text(t, s, y) for t, s, y in zip(tid, slots, yx)]
