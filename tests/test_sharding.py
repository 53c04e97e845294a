"""Episodes sharded over devices (``--devices N``) and hosts (``jax.distributed``), on CPU.

The device runs are subprocesses with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
(the flag must be set before JAX starts). One cheap task without a demonstration (PickXtimes:
the ledger planner's pick/place/press plans). Per-episode results (status, reason, steps,
decisions with their grounded subgoals and prompt hashes, completed steps with their ticks)
must be identical on 4 devices and on 1 in the same batch (also with an empty padding slot),
and after a two-process loopback sweep (jax.distributed, merged by process 0). To keep the file fast the rollout limit is cut to
``LIMIT`` steps (``envs.tasks.base.EPISODE_LIMIT`` patched in the subprocesses; episodes 0..3 take
385, 170, 279 and 168 steps unlimited). Every outcome is compared with the one-device run, none pinned.
"""
import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from ledger_jax import config as C
from ledger_jax import distributed as DI
from ledger_jax import results as R
from ledger_jax import sharding as SH

TASK = "PickXtimes"
LIMIT = 200
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env(devices: int):
    return dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", PYTHONUNBUFFERED="1",
                JAX_PLATFORMS="cpu")


def _key(r):
    return (r["task"], r["seed"], r["index"], r["status"], r["reason"], r["steps"], r["demo_steps"],
            tuple((d.get("subgoal"), d.get("status"), d.get("prompt_sha")) for d in r["decisions"]),
            tuple((c["subgoal"], c["obj"], c["t"]) for c in r["completed"]))


# ----------------------------------------------------------------------------- device runs
PATCH = f"from envs.tasks import base; base.EPISODE_LIMIT = {LIMIT}\n"
SCRIPT = PATCH + r"""
import sys
from ledger_jax import config as C, sweep
out = sys.argv[1]
for n in (1, 4):
    cfg = C.SweepConfig(tasks=("PickXtimes",), episodes=4, seeds=(7,), batch=4, devices=n, backend="cpu",
                        out=f"{out}/d{n}")
    sweep.run(cfg, progress=False)
# 3 episodes on 4 devices: the batch stays 4 (the compiled runner is reused), one slot stays empty.
sweep.run(C.SweepConfig(tasks=("PickXtimes",), episodes=3, episode_offset=1, seeds=(7,), batch=4, devices=4,
                        backend="cpu", out=f"{out}/d4pad"), progress=False)
"""


@pytest.fixture(scope="module")
def device_runs(tmp_path_factory):
    """The same 4 episodes, batch 4, on 1 device and on 4 (4 forced host devices), one process."""
    out = tmp_path_factory.mktemp("shard")
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(out)], env=_env(4), cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return out


def test_four_devices_give_the_same_episodes_as_one(device_runs):
    one = {(r["seed"], r["index"]): _key(r) for r in R.read_episodes(str(device_runs / "d1" / "episodes.jsonl"))}
    four = {(r["seed"], r["index"]): _key(r) for r in R.read_episodes(str(device_runs / "d4" / "episodes.jsonl"))}
    assert sorted(one) == [(7, i) for i in range(4)]
    assert four == one
    pad = {(r["seed"], r["index"]): _key(r) for r in R.read_episodes(str(device_runs / "d4pad" / "episodes.jsonl"))}
    assert pad == {k: one[k] for k in ((7, 1), (7, 2), (7, 3))}
    assert "success" in {k[3] for k in one.values()}       # episodes that reach the goal are among those compared
    assert all(k[5] > 100 and len(k[7]) >= 3 for k in one.values())     # real episodes: steps, decisions
    m1 = json.load(open(device_runs / "d1" / "results.json"))["metadata"]
    m4 = json.load(open(device_runs / "d4" / "results.json"))["metadata"]
    assert (m1["devices"], m4["devices"]) == (1, 4)
    assert m4["device"]["local"] == 4 and m4["device"]["used"] == 4
    assert m4["throughput"]["episodes"] == 4 and m4["throughput"]["episodes_per_hour"] > 0


def test_two_hosts_on_loopback_merge_to_the_same_episodes(device_runs, tmp_path):
    """Two processes joined by jax.distributed on 127.0.0.1 (2 forced CPU devices each, so the global
    device count is 4), each stepping its share (one episode) on one local device. Process 0 merges."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "hosts"
    procs = []
    for i in range(2):
        cmd = [sys.executable, "-c", PATCH + "import sys; from ledger_jax import sweep; sys.exit(sweep.main())", "--tasks", TASK, "--episodes", "2", "--episode-offset", "1",
               "--batch", "1", "--devices", "1", "--backend", "cpu", "--out", str(out), "--no-progress",
               "--coordinator", f"127.0.0.1:{port}", "--num-hosts", "2", "--host-index", str(i)]
        procs.append(subprocess.Popen(cmd, env=_env(2), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      text=True))
    logs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(l[-2000:] for l in logs)
    parts = [R.read_episodes(str(out / f"episodes.part-{i}.jsonl")) for i in range(2)]
    assert [[r["index"] for r in p] for p in parts] == [[1], [2]]         # round robin, disjoint
    merged = R.read_episodes(str(out / "episodes.jsonl"))
    ref = {(r["seed"], r["index"]): _key(r) for r in R.read_episodes(str(device_runs / "d1" / "episodes.jsonl"))}
    assert {(r["seed"], r["index"]): _key(r) for r in merged} == {k: ref[k] for k in ((7, 1), (7, 2))}
    res = json.load(open(out / "results.json"))
    assert res["episodes"] == 2
    assert [h["host_index"] for h in res["metadata"]["hosts"]] == [0, 1]
    assert all(h["devices"] == 1 and h["device"]["count"] == 4 and h["device"]["local"] == 2
               for h in res["metadata"]["hosts"])


# ----------------------------------------------------------------------------- host logic (no JAX run)
def test_devices_field_and_named_errors():
    assert C.SweepConfig().devices == 1
    assert C.from_mapping({"devices": "all"}).devices == "all"
    assert C.from_mapping({"devices": "4", "batch": 8}).devices == 4
    with pytest.raises(C.ConfigError, match=r"'devices'.*'two'"):
        C.from_mapping({"devices": "two"})
    with pytest.raises(C.ConfigError, match=r"'devices': must be"):
        C.from_mapping({"devices": 0})
    with pytest.raises(C.ConfigError, match=r"'batch' \(6\) must be a multiple of field 'devices' \(4\)"):
        C.from_mapping({"devices": 4, "batch": 6})
    n = SH.available()
    assert SH.resolve("all") == n and SH.resolve(1) == 1
    with pytest.raises(C.ConfigError, match=rf"'devices': asked for {n + 1} devices but this process has {n} local"):
        SH.resolve(n + 1)
    assert [SH.round_up(b, 4) for b in (1, 4, 5, 8)] == [4, 4, 8, 8]


def test_hosts_share_every_episode_exactly_once_and_resume_skips_done():
    tasks, seeds, idx = ("A", "B"), (7, 42), range(5)
    shares = [DI.Cluster(3, i, "h:1").assign(tasks, "test", seeds, idx) for i in range(3)]
    wanted = [w for w, _ in shares]
    every = {(t, "test", s, i) for t in tasks for s in seeds for i in idx}
    assert set().union(*wanted) == every and sum(len(w) for w in wanted) == len(every)
    # Resume: what any file holds is skipped; the share itself does not change (no race between hosts).
    done = {("A", "test", 7, 0), ("B", "test", 42, 4)}
    again = [DI.Cluster(3, i, "h:1").assign(tasks, "test", seeds, idx, done) for i in range(3)]
    assert [w for w, _ in again] == wanted
    pend = {(t, "test", s, i) for _, p in again for t, l in p.items() for s, i in l}
    assert pend == every - done
    with pytest.raises(C.ConfigError, match="--host-index"):
        DI.Cluster(2, 2, "h:1")
    with pytest.raises(C.ConfigError, match="--coordinator"):
        DI.Cluster(2, 0)


def _rec(task, i, status="success", steps=10):
    return {"task": task, "suite": "Counting", "split": "test", "seed": 7, "index": i, "status": status,
            "reason": status, "steps": steps, "decisions": [], "planner": "ledger"}


def test_merge_gathers_overlapping_parts_without_duplicates_or_losses(tmp_path):
    out = str(tmp_path)
    for r in [_rec("PickXtimes", 0), _rec("PickXtimes", 2), _rec("BinFill", 0, "fail")]:
        R.append_episode(os.path.join(out, "episodes.part-0.jsonl"), r)
    for r in [_rec("PickXtimes", 1), _rec("PickXtimes", 2, steps=99), _rec("BinFill", 1)]:
        R.append_episode(os.path.join(out, "episodes.part-1.jsonl"), r)
    with open(os.path.join(out, "episodes.part-1.jsonl"), "a") as f:
        f.write('{"task": "PickXtimes", "ind')                        # a host killed mid-write
    for i in range(2):
        json.dump({"host_index": i, "num_hosts": 2, "devices": 2, "config": {"planner": "ledger"}},
                  open(os.path.join(out, f"meta.part-{i}.json"), "w"))
    with pytest.warns(UserWarning, match="unreadable"):
        res = DI.merge(out)
    lines = [json.loads(l) for l in open(os.path.join(out, "episodes.jsonl"))]
    keys = [R.episode_key(r) for r in lines]
    assert len(keys) == len(set(keys)) == 5
    assert set(keys) == {(t, "test", 7, i) for t, i in [("PickXtimes", 0), ("PickXtimes", 1), ("PickXtimes", 2),
                                                        ("BinFill", 0), ("BinFill", 1)]}
    # The overlap keeps the lowest host's record; merging again changes nothing.
    assert [r["steps"] for r in lines if r["task"] == "PickXtimes" and r["index"] == 2] == [10]
    assert res["episodes"] == 5 and res["tasks"]["PickXtimes"]["episodes"] == 3
    assert res["tasks"]["BinFill"]["success_rate"] == 0.5
    assert [h["host_index"] for h in res["metadata"]["hosts"]] == [0, 1]
    before = open(os.path.join(out, "episodes.jsonl")).read()
    with pytest.warns(UserWarning):
        again = DI.merge(out, metadata={"wall_s": 12.5, "config": {"planner": "ledger"}})
    assert open(os.path.join(out, "episodes.jsonl")).read() == before
    # a merging run's own metadata (a single-process --resume of a multi-part directory) heads the
    # results; the parts' metadata stay under "hosts"
    assert again["metadata"]["wall_s"] == 12.5 and "host_index" not in again["metadata"]
    assert [h["host_index"] for h in again["metadata"]["hosts"]] == [0, 1]


def test_concurrent_physics_calls_do_not_share_state():
    """N devices call the C MuJoCo callback at the same time: each call must step its own MjData
    (a shared one gave wrong worlds or a segfault). Threads calling at once == one by one."""
    from envs.physics.cpu import CpuStepper
    from envs.scene import SceneSpec, build_scene, default_state
    scene = build_scene(SceneSpec(cube=4))
    m, W = scene.mj_model, 8
    rng = np.random.default_rng(0)
    q, mp, mq = (np.asarray(x, np.float32) for x in default_state(scene))
    qpos = np.repeat(q[None], W, 0)
    qpos[:, scene.arm_qpos_adr] += rng.normal(0, 0.3, (W, 7)).astype(np.float32)
    args = [qpos, np.zeros((W, m.nv), np.float32), np.zeros((W, m.nv), np.float32),
            rng.uniform(-1, 1, (W, m.nu)).astype(np.float32), np.zeros((W, m.nbody, 6), np.float32),
            np.repeat(mp[None], W, 0), np.repeat(mq[None], W, 0), np.zeros(W, np.float32), np.zeros(W, np.int32)]
    stepper = CpuStepper(scene, nthread=1)

    def one(w):
        return stepper(40, *[a[w:w + 1] for a in args])

    ref = [one(w) for w in range(W)]
    for _ in range(3):
        got = [None] * W
        threads = [threading.Thread(target=lambda w=w: got.__setitem__(w, one(w))) for w in range(W)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for w in range(W):
            for a, b in zip(ref[w], got[w]):
                np.testing.assert_array_equal(a, b)
