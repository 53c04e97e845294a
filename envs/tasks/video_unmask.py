"""VideoUnmask (Permanence): remember which container came down over which cube.

Scene: 3 cubes (distinct colours of red/green/blue/yellow/purple/orange), 15 container slots
in a 3 x 5 grid of cells 0.11 m apart (random cells, +-1 cm jitter, yaw +-0.25 rad).
Easy 3 containers, medium 5, hard 6-15 (uniform); the 3 cubes sit under the first 3.
Demonstration (64 ticks): the containers start 0.12 m up (the first frame shows the cubes),
hold, and come down over the cubes by tick ~36 (PD wrenches; the robot stays home).
Task: lift the container hiding the named cube (z > 0.15 m); hard: then put it down
(released, resting) and lift the one hiding a second named cube. Fail: lifting (or
grasping and raising > 3 cm) any other container.
Instruction: "watch the video carefully, then pick up the container hiding the {c1} cube"
[+ ", finally pick up another container hiding the {c2} cube"].
"""
import jax
import jax.numpy as jnp

from envs.tasks.containers import ContainerTask, grid_layout


class VideoUnmask(ContainerTask):
    name = "VideoUnmask"
    short = "Video Umsk"
    n_containers = 15
    demo_steps = 64

    def sample(self, key, difficulty):
        k1, k2, k3 = jax.random.split(key, 3)
        n_hard = jax.random.randint(k2, (), 6, 16)
        n_active = jnp.select([difficulty == 0, difficulty == 1], [3, 5], n_hard)
        xy = grid_layout(k1, n_active, self.n_containers)
        n_picks = jnp.where(difficulty == 2, 2, 1)
        return self.assemble(k3, difficulty, xy, n_active, 0, n_picks)


TASK = VideoUnmask()
