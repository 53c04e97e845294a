"""Most contacts active at once (C MuJoCo, dist < 0, per condim) per task over the embedded default sweep.

Wraps the cpu backend's mj_step so every substep is counted; C MuJoCo keeps only active contacts,
which is what MJX's max_contact_points cap must hold. Scratch (session 9), not in the repo."""
import collections, json, sys, threading
import mujoco as _mj
import numpy as np
import envs.physics.cpu as cpu

PEAK = collections.defaultdict(lambda: collections.Counter())
LOCK = threading.Lock()
NAMES = {}

class Shim:
    def __getattr__(self, k):
        return getattr(_mj, k)
    @staticmethod
    def mj_step(m, d, nsub=1):
        best = collections.Counter()
        for _ in range(nsub):
            _mj.mj_step(m, d)
            n = d.ncon
            if n:
                dim = d.contact.dim[:n]; act = d.contact.dist[:n] < 0
                for c in np.unique(dim):
                    best[int(c)] = max(best[int(c)], int(np.sum(act & (dim == c))))
        key = id(m)
        with LOCK:
            for c, v in best.items():
                PEAK[key][c] = max(PEAK[key][c], v)

cpu.mujoco = Shim()
orig_init = cpu.CpuStepper.__init__
def init(self, scene, nthread=None):
    orig_init(self, scene, nthread)
    NAMES[id(self.m)] = (scene.spec, self.m)
cpu.CpuStepper.__init__ = init

from ledger_jax import sweep
from mujoco.mjx._src.collision_driver import make_condim
import envs
n = sys.argv[1] if len(sys.argv) > 1 else "3"
for task in sorted(envs.TASKS):
    PEAK.clear(); NAMES.clear()
    rc = sweep.main(["--tasks", task, "--episodes", n, "--backend", "cpu", "--no-progress", "--out", f"/tmp/census/{task}"])
    for key, peak in PEAK.items():
        spec, m = NAMES[key]
        rows = collections.Counter(make_condim(m).tolist())
        print(json.dumps({"task": task, "rc": rc, "peak_active_per_condim": dict(peak),
                          "mjx_contacts_per_condim": dict(rows)}), flush=True)
