"""VideoUnmaskSwap (Permanence): follow the cubes through container swaps.

Scene: 3 cubes; easy 3 containers in a line (0.15 m apart) or a triangle (side 0.20 m),
medium and hard 4 in a square (side 0.24 m); layout rotated +-0.3 rad, shifted +-2 cm.
The cubes sit under the first 3 containers (the 4th is empty).
Demonstration (215 ticks): containers start up (cubes visible), come down by tick ~36, then
1-2 (easy), 1-2 (medium) or 2-3 (hard) swaps of 50 ticks each starting at tick 42: the pair
moves on mirrored bowed paths, raised 5 mm, each carrying its cube along (PD wrenches).
Task: lift the container hiding the named cube; easy 1-2 picks (50/50), medium 1, hard 2
(put the first down in between). Fail: any other container raised or lifted.
Instruction: "watch the video carefully, then pick up the container hiding the {c1} cube"
[+ ", finally pick up another container hiding the {c2} cube"].
"""
import jax
import jax.numpy as jnp

from envs.tasks.containers import ContainerTask, shape_layout


class VideoUnmaskSwap(ContainerTask):
    name = "VideoUnmaskSwap"
    short = "Video UmskS"
    n_containers = 4
    demo_steps = 215

    def sample(self, key, difficulty):
        k1, k2, k3, k4, k5 = jax.random.split(key, 5)
        shape = jnp.where(difficulty == 0, jax.random.randint(k1, (), 0, 2), 2)
        n_active = jnp.where(shape == 2, 4, 3)
        xy = shape_layout(k2, shape)
        n_swaps = jnp.where(difficulty == 2, jax.random.randint(k4, (), 2, 4), jax.random.randint(k4, (), 1, 3))
        n_picks = jnp.select([difficulty == 0, difficulty == 1], [jax.random.randint(k5, (), 1, 3), 1], 2)
        return self.assemble(k3, difficulty, xy, n_active, n_swaps, n_picks)


TASK = VideoUnmaskSwap()
