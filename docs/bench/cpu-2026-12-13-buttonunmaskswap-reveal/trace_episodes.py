"""# host: run chosen (seed, index) episodes of a task through the closed loop on CPU and pickle per-step traces
(task time, stage, executor phase and subgoal, TCP, gripper, button depths, object poses, grasps,
tracks). Usage (from the tree under test): PYTHONPATH=. python docs/bench/cpu-2026-12-13-buttonunmaskswap-reveal/trace_episodes.py
--eps 7:4,0:0 --batch 2 --out /tmp/t.pkl; then show_trace.py /tmp/t.pkl 7:4 55 100 2, knock_check.py /tmp/t.pkl."""
import argparse, json, pickle, sys, time
import numpy as np
import jax, jax.numpy as jnp
sys.path.insert(0, ".")
import envs
from ledger_jax import config as C, harness as H, job as J
from ledger_jax.harness import device as D
from ledger_jax.planner import make_planner
from envs.tasks import base as TB


_step = D.step


def diag_step(loop, sl):
    """``device.step`` with the traced fields added to its record (the scripted policy's state is ``sl.pol``)."""
    out, rec = _step(loop, sl)
    frozen = ~sl.active | sl.waiting | (sl.s.task.status != TB.RUNNING)
    rec["stepped"] = ~frozen
    rec["t"] = sl.s.task.t
    rec["stage"] = sl.s.task.stage
    rec["phase"] = sl.pol.phase
    rec["tid"] = sl.pol.cur.tid
    rec["cmd_pos"] = sl.pol.cmd_pos
    rec["obj_vel"] = sl.s.obs.obj_vel
    rec["status"] = sl.s.task.status
    rec["trk_pos"] = out.trk.position
    rec["trk_vis"] = out.trk.visible
    rec["trk_follow"] = out.trk.follow
    rec["trk_obj"] = out.trk.obj
    rec["trk_cov"] = out.trk.covered_since
    rec["est_slot"] = sl.pol.slot
    return out, rec


D.step = diag_step     # device.chunk looks the step up when it traces


class DiagRunner(H.TaskRunner):
    def _collect_demo(self, host, rec):
        part = jax.device_get({k: v for k, v in rec.items() if k not in ("video",)})
        st = np.asarray(part["stepped"])
        for i in range(self.B):
            h = host[i]
            if h is None:
                continue
            m = st[:, i]
            if not m.any():
                continue
            tr = self.traces.setdefault((h.seed, h.index), {})
            for k, v in part.items():
                if k in ("in_demo",):
                    continue
                tr.setdefault(k, []).append(np.asarray(v)[:, i][m])
        return super()._collect_demo(host, rec)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="ButtonUnmaskSwap")
    p.add_argument("--eps", required=True, help="seed:index,seed:index,...")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--planner", default="ledger")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    queue = [tuple(int(x) for x in e.split(":")) for e in a.eps.split(",")]
    cfg = C.SweepConfig(tasks=(a.task,), planner=a.planner, backend="cpu", batch=a.batch, out=a.out)
    task = envs.TASKS[a.task]
    planner = make_planner(a.planner)
    runner = DiagRunner(task, cfg, planner, J.make_policy(cfg))
    runner.traces = {}
    recs = []
    t0 = time.time()
    def done(r):
        recs.append(r)
        print(r["seed"], r["index"], r["difficulty"], r["status"], r["reason"], r["steps"],
              [(d["tick"], d.get("subgoal")) for d in r["decisions"]], f"{time.time()-t0:.0f}s", flush=True)
    runner.run(queue, done)
    traces = {k: {f: np.concatenate(v, 0) for f, v in tr.items()} for k, tr in runner.traces.items()}
    with open(a.out, "wb") as f:
        pickle.dump(dict(recs=recs, traces=traces, slots=dict(container=task.slots("container"), cube=task.slots("cube"), button=task.slots("button"))), f)

main()
