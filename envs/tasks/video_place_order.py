"""VideoPlaceOrder (Reference): place the cube on the m-th target of the demonstrated order.

See ``envs.tasks.placing`` for the scene and checks. 4 targets; easy: 1 cube, 2 placements;
medium: 3 cubes, 3 placements; hard: 3 cubes, 4 placements and two targets swap places after
the demonstration. The press comes after a random placement (1 .. L-1).
Demonstration (560 ticks): the cube is placed on ``seq[0..L-1]`` (distinct targets) with the
press in between, the robot goes home. Answer: ``seq[m-1]``, m uniform in 1..L.
Instruction: "watch the video carefully, then place the {color} cube on the {m-th} target it
was previously placed on".
"""
import jax
import jax.numpy as jnp

from envs import vocab
from envs.tasks import base
from envs.tasks.placing import MAX_PLACE, PlacingTask


class VideoPlaceOrder(PlacingTask):
    name = "VideoPlaceOrder"
    short = "Video PlcOrd"
    demo_steps = 560

    def sample(self, key, difficulty):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        L = difficulty + 2
        seq = jax.random.permutation(k1, 4)[:MAX_PLACE]
        press_after = jax.random.randint(k2, (), 1, L)
        m = jax.random.randint(k3, (), 1, L + 1)
        answer = seq[m - 1]
        return self.assemble(k4, difficulty, 4, seq, L, press_after, answer, dict(m=m.astype(jnp.int32)))

    def instruction(self, ep):
        c = base.color_name(ep.obj_color[self.slots("cube")[0]])
        nth = vocab.ordinal(int(ep.p["m"]))
        return f"watch the video carefully, then place the {c} cube on the {nth} target it was previously placed on"


TASK = VideoPlaceOrder()
