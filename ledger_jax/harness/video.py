"""# host: frames of the closed loop: episode videos (``--videos N``) and the planner's annotated frame.

A filmed episode keeps, per stepped control step, the world poses, colours and the ledger's tracks
(the chunk record's ``video`` part); when it ends, the front frame is rendered for every second
step, each tracked object's letter drawn at its track, with the ledger's objects listed beside it.
"""
from __future__ import annotations

import os

import jax
import numpy as np

from ledger_jax.harness import device as D

FIELDS = ("xpos", "xquat", "rgba", "pos", "vis", "cov")


class Frames:
    """# host: one task's renderer on the host side (the front render is jitted once)."""

    def __init__(self, env, task_name: str):
        self.env, self.task_name = env, task_name
        self._render = None

    def front_rgb(self, xpos, xquat, rgba) -> np.ndarray:
        """One world's front RGB frame."""
        if self._render is None:
            r = self.env.renderer
            self._render = D.jit(lambda xpos, xquat, rgba: r.render(xpos, xquat, rgba, "front")[0])
        return np.asarray(jax.device_get(self._render(xpos, xquat, rgba)))

    def annotated(self, s, i: int, h, trk_i) -> np.ndarray:
        """Slot ``i``'s front frame (``s``: the batched EnvState), rendered now, each tracked object's
        letter at its track."""
        from envs.render.video import annotate
        rgb = self.front_rgb(s.phys.xpos[i], s.phys.xquat[i], s.rgba[i])
        n = len(h.letters)
        return annotate(rgb, h.letters, np.asarray(trk_i.position)[:n], valid=np.asarray(trk_i.visible)[:n])

    def demonstration(self, h, rows, max_frames: int = 32) -> np.ndarray:
        """uint8[F, H, W, 3]: ``max_frames`` evenly spaced front frames of a demonstration (``rows``:
        its per-step ``xpos``, ``xquat``, ``rgba``, ``trk_xy``, ``trk_ok``), each tracked object's
        letter drawn at its track (what a video captioner is given)."""
        from envs.render.video import annotate
        T, n = len(rows["xpos"]), len(h.letters)
        out = []
        for t in np.linspace(0, T - 1, min(max_frames, T)).round().astype(int):
            rgb = self.front_rgb(rows["xpos"][t], rows["xquat"][t], rows["rgba"][t])
            out.append(annotate(rgb, h.letters, rows["trk_xy"][t][:n], valid=rows["trk_ok"][t][:n]))
        return np.stack(out)

    def collect(self, host, vrec) -> None:
        """Keep the stepped frames' poses and tracks of the episodes being filmed."""
        rows = [i for i, h in enumerate(host) if h is not None and h.video is not None]
        if not rows:
            return
        v = jax.device_get(vrec)
        for i in rows:
            for k in np.nonzero(np.asarray(v["stepped"])[:, i])[0]:
                host[i].video.append(tuple(np.asarray(v[f])[k, i] for f in FIELDS))

    def write(self, h, out: str, every: int = 2) -> str:
        """MP4 of one episode: the annotated front frame and the ledger's objects beside it."""
        import cv2

        from envs.render.video import annotate, write_mp4
        n = len(h.letters)
        frames = []
        for t, (xpos, xquat, rgba, pos, vis, cov) in enumerate(h.video[::every]):
            rgb = annotate(self.front_rgb(xpos, xquat, rgba), h.letters, pos[:n], valid=vis[:n])
            panel = np.full((rgb.shape[0], 320, 3), 24, np.uint8)
            lines = [f"{self.task_name} seed {h.seed} ep {h.index}", f"tick {t * every + 1}"]
            for k in range(n):
                state = "covered" if cov[k] >= 0 else ("seen" if vis[k] else "lost")
                lines.append(f"{h.letters[k]} {h.descriptions[k].split(' (')[0]}: [{pos[k][0]:.0f}, {pos[k][1]:.0f}] {state}")
            for j, line in enumerate(lines[:20]):
                cv2.putText(panel, line, (6, 16 + 12 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (230, 230, 230), 1,
                            cv2.LINE_AA)
            frames.append(np.concatenate([rgb, panel], 1))
        path = os.path.join(out, "videos", f"{self.task_name}_seed{h.seed}_ep{h.index}.mp4")
        return write_mp4(np.stack(frames), path, fps=20.0 / every)
