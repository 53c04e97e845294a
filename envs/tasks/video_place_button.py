"""VideoPlaceButton (Reference): place the cube on the target used right before / after the press.

See ``envs.tasks.placing`` for the scene and checks. Easy: 1 cube, 3 targets; medium: 3
cubes, 4 targets; hard: as medium plus two targets swap places after the demonstration.
Demonstration (360 ticks): the cube is placed on target ``seq[0]``, the button is pressed,
the cube is placed on ``seq[1]`` (two distinct random targets), the robot goes home.
Answer (50/50): ``seq[0]`` ("before") or ``seq[1]`` ("after").
Instruction: "watch the video carefully, then place the {color} cube on the target right
{before|after} the button was pressed".
"""
import jax
import jax.numpy as jnp

from envs.tasks import base
from envs.tasks.placing import MAX_PLACE, PlacingTask


class VideoPlaceButton(PlacingTask):
    name = "VideoPlaceButton"
    short = "Video PlcBtn"
    demo_steps = 360

    def sample(self, key, difficulty):
        k1, k2, k3 = jax.random.split(key, 3)
        n_targets = jnp.where(difficulty == 0, 3, 4)
        perm = jax.random.permutation(k1, 4)
        perm = perm[jnp.argsort(jnp.where(perm < n_targets, 0, 1) * 10 + jnp.arange(4))]  # active first
        seq = perm[:MAX_PLACE]
        after = jax.random.bernoulli(k2)
        answer = jnp.where(after, seq[1], seq[0])
        return self.assemble(k3, difficulty, n_targets, seq, 2, 1, answer, dict(after=after))

    def instruction(self, ep):
        c = base.color_name(ep.obj_color[self.slots("cube")[0]])
        when = "after" if bool(ep.p["after"]) else "before"
        return f"watch the video carefully, then place the {c} cube on the target right {when} the button was pressed"


TASK = VideoPlaceButton()
