"""The benches' own machinery: policy variant names, the profiler-trace summary, solver overrides."""
import gzip
import json
import os

import pytest

from ledger_jax.bench.policy import parse_variants
from ledger_jax.bench.profiling import summarize_trace


def test_parse_variants_knobs_and_errors():
    v = parse_variants("base; fused+unroll+steps ;unroll+cudnn")
    assert [x["name"] for x in v] == ["base", "fused+unroll+steps", "unroll+cudnn"]
    assert v[0] == dict(name="base", unroll_expert=False, fused=False, unroll_steps=False, attn_impl="xla",
                        presplit=False, split_attn=False)
    assert v[1]["fused"] and v[1]["unroll_steps"] and v[1]["unroll_expert"] and v[1]["attn_impl"] == "xla"
    assert v[2]["attn_impl"] == "cudnn" and not v[2]["fused"]
    with pytest.raises(ValueError, match="unknown knob 'fuse'"):
        parse_variants("fuse")
    with pytest.raises(ValueError, match="'steps' needs 'fused'"):
        parse_variants("steps")


def _trace(tmp_path, events):
    d = tmp_path / "plugins" / "profile" / "run1"
    d.mkdir(parents=True)
    with gzip.open(d / "host.trace.json.gz", "wt") as f:
        json.dump({"traceEvents": events}, f)
    return str(tmp_path)


def test_summarize_trace_counts_busy_time_and_top_kernels(tmp_path):
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}}]
    kern = [{"ph": "X", "pid": 1, "tid": 1, "name": "gemm", "ts": 0, "dur": 100},
            {"ph": "X", "pid": 1, "tid": 2, "name": "gemm", "ts": 50, "dur": 100},   # overlaps the first
            {"ph": "X", "pid": 1, "tid": 1, "name": "softmax", "ts": 300, "dur": 20},
            {"ph": "X", "pid": 2, "tid": 1, "name": "python", "ts": 0, "dur": 10_000}]  # host: ignored
    s = summarize_trace(_trace(tmp_path, meta + kern), calls=2)
    assert s["kernels_per_call"] == 1.5
    assert s["kernel_ms_per_call"] == pytest.approx(0.110)      # (100 + 100 + 20) us / 2
    assert s["busy_ms_per_call"] == pytest.approx(0.085)        # union (150 + 20) us / 2
    assert s["span_ms"] == pytest.approx(0.320)
    assert [t["name"] for t in s["top"]] == ["gemm", "softmax"]
    assert summarize_trace(_trace(tmp_path / "x", meta[1:] + kern[3:]), 1)["error"].startswith("no device")


def test_physics_bench_applies_solver_overrides():
    from ledger_jax.bench.physics import run
    res = run("cpu", worlds=2, steps=2, scene_name="cubes6", repeats=1, iterations=1, ls_iterations=3)
    assert (res["solver_iterations"], res["ls_iterations"], res["solver"]) == (1, 3, "mjSOL_NEWTON")
    assert res["cube_drift_mm_max"] < 1.0          # resting cubes stay where they were put
    with pytest.raises(ValueError, match="--solver"):
        run("cpu", worlds=1, steps=1, scene_name="cubes6", repeats=1, solver="pgs")


def test_physics_bench_applies_jacobian_override():
    from ledger_jax.bench.physics import run
    res = run("cpu", worlds=1, steps=1, scene_name="cubes6", repeats=1, jacobian="dense", solver="cg", cone="elliptic")
    assert (res["jacobian"], res["solver"], res["cone"]) == ("mjJAC_DENSE", "mjSOL_CG", "mjCONE_ELLIPTIC")
    with pytest.raises(ValueError, match="--cone"):
        run("cpu", worlds=1, steps=1, scene_name="cubes6", repeats=1, cone="square")
    with pytest.raises(ValueError, match="--jacobian"):
        run("cpu", worlds=1, steps=1, scene_name="cubes6", repeats=1, jacobian="banded")


def test_physics_bench_cpu_backend_runs_on_the_cpu_device_anywhere(monkeypatch):
    """A process whose default device is an accelerator (faked) still runs ``--backend cpu`` (its
    programs are pinned to the CPU device, where the custom call exists) and says where it ran."""
    import jax
    from ledger_jax.bench.physics import run
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    res = run("cpu", worlds=2, steps=1, scene_name="cubes6", repeats=1)
    assert (res["backend"], res["platform"], res["diverged_worlds"]) == ("cpu", "cpu", 0)
    assert res["implicit"] is None     # the mjx step's choice, not the cpu backend's
    with pytest.raises(ValueError, match="--implicit full: only the mjx backend has this choice"):
        run("cpu", worlds=2, steps=1, scene_name="cubes6", repeats=1, implicit="full")


@pytest.mark.gpu
def test_physics_bench_mjx_on_the_accelerator():
    """The GPU bench's initial state comes from the cpu backend's reset, run on the CPU device (on the
    GPU's default device it failed with XLA's NOT_FOUND for the custom call on CUDA)."""
    from ledger_jax.bench.physics import run
    res = run("mjx", worlds=4, steps=2, scene_name="cubes6", repeats=1, max_contact_points=64)
    assert res["platform"] != "cpu" and res["diverged_worlds"] == 0 and res["active_contacts_dropped"] == 0
    assert (res["implicit"], res["implicit_block_dofs"]) == ("blocks", 9)
    assert run("cpu", worlds=2, steps=1, scene_name="cubes6", repeats=1)["platform"] == "cpu"


def test_episodes_bench_compile_only_runs_no_episode(capsys):
    from ledger_jax.bench.episodes import main
    assert main(["--tasks", "PickXtimes", "--episodes", "2", "--backend", "cpu", "--compile-only"]) == 0
    rows = [json.loads(l[len("[row] "):]) for l in capsys.readouterr().out.splitlines() if l.startswith("[row] ")]
    assert [r["task"] for r in rows] == ["PickXtimes"]
    assert rows[0]["compile_only"] and rows[0]["chunk_compile_s"] > 0 and "success" not in rows[0]


def test_runner_compile_rejects_unknown_mode():
    from policies.rollout import cached_runner
    r = cached_runner("PickXtimes", backend="cpu")
    with pytest.raises(ValueError, match="mode: unknown mode 'greedy'"):
        r.compile(r.env.episodes("test", 0, [0]), mode="greedy")


def test_gpu_explore_groups_named_in_the_docs_exist():
    """Every `gpu_explore.sh GROUP` a doc names is one of the script's groups, and each listed group
    has its function (a renamed or dropped group would leave the docs pointing at nothing)."""
    import re
    import subprocess
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = os.path.join(root, "ledger_jax", "bench", "gpu_explore.sh")
    src = open(script).read()
    groups = re.search(r'^ALL="([^"]*)"', src, re.M).group(1).split()
    assert len(groups) == len(set(groups)) > 0
    for g in groups:
        assert re.search(rf"^grp_{g.replace('-', '_')}\(\) \{{", src, re.M), g
        assert re.search(rf"^#   {re.escape(g)}\s", src, re.M), f"{g} is not described in the header"
    subprocess.run(["bash", "-n", script], check=True)
    named = set()
    for doc in ("README.md", "BENCHMARKS.md", os.path.join("docs", "MULTIHOST.md")):
        text = open(os.path.join(root, doc)).read()
        for cmd in re.findall(r"gpu_explore\.sh((?: [a-z][a-z0-9-]*)+)", text):
            named.update(cmd.split())
        named.update(re.findall(r"\(`([a-z]+(?:-[a-z0-9]+)+)`[,;)]", text))
    unknown = {n for n in named if n not in groups and re.fullmatch(r"(physics|render|policy|tasks|loop|paper|gpu)-[a-z0-9-]+", n)}
    assert not unknown, f"docs name gpu_explore groups that do not exist: {sorted(unknown)}"
    assert {"physics-implicit", "render-fused-vs-xla", "paper-protocol", "loop-batch"} <= named


def _ep(task, index, step, planner, success, seed=7):
    return {"task": task, "split": "test", "seed": seed, "index": index, "planner": planner,
            "status": "success" if success else "timeout", "reason": "success" if success else "timeout",
            "assisted": False, "assists": [], "steps": 10, "checkpoint": {"path": f"RUN/checkpoints/{step}", "step": step}}


def test_curve_groups_by_checkpoint_step_and_row(tmp_path, capsys):
    """``bench curve``: success per suite and Avg against the step, one row per planner, from the
    episodes' own checkpoint field; records without a checkpoint are refused."""
    from ledger_jax.bench.curve import main
    from ledger_jax import results as R
    runs = []
    # step 500: PickXtimes 1 of 2 (Counting 50), VideoUnmask 0 of 2; step 1000: 2 of 2 and 1 of 2
    for step, wins in ((500, {"PickXtimes": [1, 0], "VideoUnmask": [0, 0]}),
                       (1000, {"PickXtimes": [1, 1], "VideoUnmask": [1, 0]})):
        d = tmp_path / f"s{step}"
        d.mkdir()
        for t, ws in wins.items():
            for i, w in enumerate(ws):
                R.append_episode(str(d / "episodes.jsonl"), _ep(t, i, step, "oracle", w))
        runs.append(str(d))
        led = tmp_path / f"ledger{step}.jsonl"          # an episodes file of another row
        R.append_episode(str(led), _ep("VideoUnmask", 0, step, "ledger", step == 1000))
        if step == 1000:                                  # as kept in docs/bench
            with open(led, "rb") as f, gzip.open(str(led) + ".gz", "wb") as g:
                g.write(f.read())
            os.remove(led)
            led = str(led) + ".gz"
        runs.append(str(led))
    out = tmp_path / "curve"
    assert main(runs + ["--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"]
    assert [p["step"] for p in res["Oracle"]] == [500, 1000]
    o500, o1000 = res["Oracle"]
    assert (o500["suites"], o500["avg"]) == ({"Counting": 0.5, "Permanence": 0.0}, 0.25)
    assert (o1000["suites"], o1000["avg"]) == ({"Counting": 1.0, "Permanence": 0.5}, 0.75)
    assert [(p["step"], p["avg"], p["episodes"]) for p in res["Ledger"]] == [(500, 0.0, 1), (1000, 1.0, 1)]
    md = (out / "curve.md").read_text()
    assert "**Oracle**" in md and "| 1000 | 4 | 2 | 100.0 | 50.0 | - | - | 75.0 |" in md
    assert os.path.getsize(out / "curve.png") > 1000
    bad = tmp_path / "scripted"
    bad.mkdir()
    rec = _ep("PickXtimes", 0, 1, "oracle", True)
    del rec["checkpoint"]
    R.append_episode(str(bad / "episodes.jsonl"), rec)
    assert main([str(bad), "--out", str(tmp_path / "c2")]) == 2
    assert "no 'checkpoint'" in capsys.readouterr().err
