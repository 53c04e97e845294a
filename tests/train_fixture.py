"""An in-memory dataset with the ``ledger_jax.data`` interface, for the training tests.

Episodes of four tasks (one per suite), each ``length`` frames of which the first ``demo`` are the
demonstration. The robot state follows smooth joint trajectories, the action at a frame is the
next frame's state (gripper -1 / 1), subgoals are vocabulary sentences with ``<y, x>`` filled
from a moving target, and the frames are synthetic ``res x res`` images: a coloured square that
moves with the frame index over a task-coloured background (the wrist view: the same square,
larger), so memory frames differ from each other. ``device_source().render`` gathers the same
frames on device, bit-identical to ``images``.
"""
from __future__ import annotations

import numpy as np

from envs import vocab

TASKS = (("PickXtimes", "Counting"), ("VideoUnmask", "Permanence"), ("VideoPlaceOrder", "Reference"),
         ("MoveCube", "Imitation"))
INSTRUCTIONS = {
    "PickXtimes": "pick up the red cube and place it on the target, repeating this action two times, then press "
                  "the button to stop",
    "VideoUnmask": "watch the video carefully, then pick up the container hiding the blue cube",
    "VideoPlaceOrder": "watch the video, then place the green cube on the targets in the order shown",
    "MoveCube": "watch the video, then move the cube to the target the same way the robot did",
}
CHUNK, NUM_FRAMES = 20, 32


class DeviceFrames:
    def __init__(self, front, wrist):
        import jax.numpy as jnp
        self.tables = {"front": jnp.asarray(front), "wrist": jnp.asarray(wrist)}

    @staticmethod
    def render(tables, episode, frame, cameras=("front", "wrist")):
        e = episode[:, None]
        return {cam: tables[cam][e, frame] for cam in cameras}


class FixtureDataset:
    format = "states"

    def __init__(self, n_episodes: int = 8, length: int = 48, demo: int = 8, res: int = 64, seed: int = 0,
                 device: bool = True, nan_episode: int = -1):
        rng = np.random.default_rng(seed)
        self.res, self.demo, self.length, self._device = res, demo, length, device
        t = np.arange(length)[None, :, None]
        phase = rng.uniform(0, 2 * np.pi, (n_episodes, 1, 8))
        q = 0.6 * np.sin(0.08 * t + phase)
        q[..., 7] = np.where(np.sin(0.15 * t[..., 0] + phase[:, :, 7]) > 0, 1.0, -1.0)
        self.state = q.astype(np.float32)
        self.action = np.concatenate([q[:, 1:], q[:, -1:]], axis=1).astype(np.float32)
        if nan_episode >= 0:
            self.action[nan_episode] = np.nan
        self.episodes = []
        self.subgoals = []
        for e in range(n_episodes):
            task, suite = TASKS[e % len(TASKS)]
            self.episodes.append(dict(episode_index=e, task=task, suite=suite, split="train", seed=0, index=e,
                                      length=length, demo_length=demo, instruction=INSTRUCTIONS[task]))
            yx = (rng.integers(20, 230), rng.integers(20, 230))
            self.subgoals.append([vocab.format_subgoal(0, [(yx[0] + f % 7, yx[1] - f % 5)], idx="first", color="red")
                                  if f % 24 < 16 else "press the button at <40, 200> to stop" for f in range(length)])
        self.front, self.wrist = self._frames(rng, n_episodes)
        self.info = {"fps": 20, "features": {"observation.state": {"dtype": "float32", "shape": [8]},
                                             "action": {"dtype": "float32", "shape": [8]}}}

    def _frames(self, rng, n):
        R, T = self.res, self.length
        bg = rng.integers(40, 200, (n, 3))
        front = np.broadcast_to(bg[:, None, None, None, :], (n, T, R, R, 3)).astype(np.uint8).copy()
        wrist = (255 - front).copy()
        s = R // 8
        for e in range(n):
            for f in range(T):
                y, x = (3 * f + 5 * e) % (R - s), (5 * f + 3 * e) % (R - s)
                front[e, f, y:y + s, x:x + s] = (255, 40 * (e % 6), 10 * (f % 25))
                wrist[e, f, y // 2:y // 2 + 2 * s, x // 2:x // 2 + 2 * s] = (20 * (f % 12), 255, 30 * (e % 8))
        return front, wrist

    # ---- the interface
    def norm_stats(self):
        out = {}
        for key, x in (("state", self.state), ("actions", self.action)):
            x = np.nan_to_num(x.reshape(-1, 8))
            out[key] = {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(),
                        "q01": np.quantile(x, 0.01, axis=0).tolist(), "q99": np.quantile(x, 0.99, axis=0).tolist()}
        return out

    def samples(self):
        return np.asarray([(e, f) for e in range(len(self.episodes)) for f in range(self.demo, self.length)], np.int32)

    def host_fields(self, samples):
        samples = np.asarray(samples)
        idx = np.minimum(samples[:, 1:2] + np.arange(CHUNK)[None], self.length - 1)
        e = samples[:, 0]
        return {
            "state": self.state[e, samples[:, 1]],
            "actions": self.action[e[:, None], idx],
            "action_is_pad": samples[:, 1:2] + np.arange(CHUNK)[None] > self.length - 1,
            "memory_index": np.linspace(0, samples[:, 1], NUM_FRAMES).T.astype(np.int32),
            "instruction": [self.episodes[i]["instruction"] for i in e],
            "subgoal": [self.subgoals[i][f] for i, f in samples],
            "task": [self.episodes[i]["task"] for i in e],
            "suite": [self.episodes[i]["suite"] for i in e],
        }

    def images(self, samples, memory_index):
        samples = np.asarray(samples)
        e, f = samples[:, 0], samples[:, 1]
        return {"front": self.front[e, f], "wrist": self.wrist[e, f], "memory": self.front[e[:, None], memory_index]}

    def device_source(self):
        return DeviceFrames(self.front, self.wrist) if self._device else None
