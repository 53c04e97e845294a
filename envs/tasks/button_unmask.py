"""ButtonUnmask (Permanence): press the button, watch the live reveal, lift the right container.

Scene: as VideoUnmask (3 cubes under the first 3 of 3 / 5 / 6-15 containers in a 3 x 5
grid, hard 2 picks) plus one button at x = -0.10, y = +-0.32 (random side, +-2 cm).
No demonstration: the containers start down, covering the cubes. Live event: 2 ticks after
the first press every container rises 0.12 m off its cube (12 ticks), stays up 14 ticks and
comes back down (22 ticks) (PD wrenches).
Task: press (depth > 5 mm), then lift the container hiding the named cube (hard: put it
down, lift the one hiding a second cube). Fail: a container raised before the press, or any
other container than the current one raised or lifted.
Instruction: "first press the button, then pick up the container hiding the {c1} cube"
[+ ", finally pick up another container hiding the {c2} cube"].
"""
import jax
import jax.numpy as jnp

from envs.tasks.containers import ContainerTask, GRID, grid_layout


class ButtonUnmask(ContainerTask):
    name = "ButtonUnmask"
    short = "Button Umsk"
    n_containers = 15
    n_buttons = 1
    live_in_demo = False
    demo_steps = 0

    def sample(self, key, difficulty):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        n_hard = jax.random.randint(k2, (), 6, 16)
        n_active = jnp.select([difficulty == 0, difficulty == 1], [3, 5], n_hard)
        xy = grid_layout(k1, n_active, self.n_containers)
        side = jnp.where(jax.random.bernoulli(k4), 1.0, -1.0)
        bxy = jnp.array([[-0.10, 0.0]]) + jnp.array([[0.0, 0.32]]) * side + \
            jax.random.uniform(k4, (1, 2), minval=-0.02, maxval=0.02)
        n_picks = jnp.where(difficulty == 2, 2, 1)
        return self.assemble(k3, difficulty, xy, n_active, 0, n_picks, button_xy=bxy)

    def instruction_head(self):
        return "first press the button, then "


TASK = ButtonUnmask()
