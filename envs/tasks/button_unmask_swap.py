"""ButtonUnmaskSwap (Permanence): press both buttons; the reveal and the swaps happen live.

Scene: as VideoUnmaskSwap (3 cubes; 3 containers in a line/triangle for easy, 4 in a square
for medium/hard) plus two buttons on the robot's left and right (x = -0.10, y = +-0.30).
No demonstration: the containers start down. Live events: 2 ticks after the first press the
containers rise off their cubes and come back down (48 ticks); the swaps (1-2 / 1-2 / 2-3,
50 ticks each) start once both buttons are pressed and the reveal is over.
Task: press both buttons (any order), then lift the container hiding the named cube (easy
1-2 picks, medium 1, hard 2 with a put-down in between). Fail: a container raised before both
presses, or any other container than the current one raised or lifted.
Instruction: "first press both buttons on the table, then pick up the container hiding the
{c1} cube" [+ ", finally pick up another container hiding the {c2} cube"].
"""
import jax
import jax.numpy as jnp

from envs.tasks.containers import ContainerTask, shape_layout


class ButtonUnmaskSwap(ContainerTask):
    name = "ButtonUnmaskSwap"
    short = "Button UmskS"
    n_containers = 4
    n_buttons = 2
    live_in_demo = False
    demo_steps = 0

    def sample(self, key, difficulty):
        k1, k2, k3, k4, k5, k6 = jax.random.split(key, 6)
        shape = jnp.where(difficulty == 0, jax.random.randint(k1, (), 0, 2), 2)
        n_active = jnp.where(shape == 2, 4, 3)
        xy = shape_layout(k2, shape)
        n_swaps = jnp.where(difficulty == 2, jax.random.randint(k4, (), 2, 4), jax.random.randint(k4, (), 1, 3))
        n_picks = jnp.select([difficulty == 0, difficulty == 1], [jax.random.randint(k5, (), 1, 3), 1], 2)
        jit = jax.random.uniform(k6, (2, 2), minval=-0.02, maxval=0.02)
        bxy = jnp.array([[-0.10, 0.30], [-0.10, -0.30]]) + jit
        return self.assemble(k3, difficulty, xy, n_active, n_swaps, n_picks, button_xy=bxy)

    def instruction_head(self):
        return "first press both buttons on the table, then "


TASK = ButtonUnmaskSwap()
