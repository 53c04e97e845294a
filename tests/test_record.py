"""``python -m ledger_jax.record`` and ``ledger_jax.data``: two VideoUnmask train episodes (a 64-frame
demonstration each) recorded on the cpu backend at 32x32 in both formats, checked by independent
readers (pyarrow, OpenCV), re-rendered on the device bit for bit against the frames the episodes
showed (their live poses drawn as the pi0.5 runner draws them), read back through ``open_dataset``
against NumPy references, resumed and refused."""
import dataclasses
import json
import os
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from envs import vocab
from ledger_jax import config as C
from ledger_jax.data import DatasetError, open_dataset, schema
from ledger_jax.data.lerobot import read_video
from ledger_jax.record import Settings, check_not_test, record
from ledger_jax.record.__main__ import main

TASK, RES, CHUNK = "VideoUnmask", 32, 50
SETTINGS = Settings(tasks=(TASK,), split="train", episodes=2, seeds=(0,), res=RES, format="both", backend="cpu",
                    batch=2, chunk=CHUNK)


@pytest.fixture(scope="module")
def runner_for():
    import envs
    from envs.render import RenderConfig, Renderer
    from policies.rollout import Runner
    env = envs.make(TASK, backend="cpu")
    runner = Runner(env, chunk=CHUNK, states=True, live_poses=True)    # logs keep every body's live pose
    return lambda task: runner


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, runner_for):
    out = str(tmp_path_factory.mktemp("demos") / "ds")
    logs = []
    summary = record(SETTINGS, out, progress=False, on_log=logs.append, runner_for=runner_for)
    return out, logs, summary


@pytest.fixture(scope="module")
def live(recorded):
    """The frames the episodes showed: every body's live pose and colours through a jitted vmap of the
    renderer, as the pi0.5 runner draws its policy's frames (``policies.pi05.closed_loop``, ``before_chunk``)."""
    import jax
    from envs.render import RenderConfig, Renderer
    from envs.tasks import TASKS
    r = Renderer(TASKS[TASK].scene, RenderConfig(width=RES, height=RES))
    fn = jax.jit(lambda p, q, c: {cam: jax.vmap(lambda a, b, g: r.render(a, b, g, cam)[0])(p, q, c)
                                  for cam in ("front", "wrist")})
    out = []
    for lg in recorded[1]:
        rgba = lg.arrays["rgba_palette"][lg.arrays["rgba_index"]]
        out.append({k: np.asarray(v) for k, v in fn(lg.live["live_xpos"], lg.live["live_xquat"], rgba).items()})
    return out


def test_lerobot_layout_read_by_pyarrow_and_opencv(recorded, live):
    out, logs, summary = recorded
    assert summary["tasks"][TASK]["kept"] == 2 and [lg.status for lg in logs] == ["success"] * 2
    info = json.load(open(os.path.join(out, "meta/info.json")))
    assert info["codebase_version"] == "v2.1" and info["fps"] == 20 and info["total_episodes"] == 2
    feats = info["features"]
    for cam in ("front", "wrist"):
        assert feats[f"observation.images.{cam}"]["dtype"] == "video"
        assert feats[f"observation.images.{cam}"]["shape"] == [RES, RES, 3]
    assert feats["observation.state"]["shape"] == [8] and feats["action"]["names"][-1] == "gripper"
    tasks = {t["task_index"]: t["task"] for t in map(json.loads, open(os.path.join(out, "meta/tasks.jsonl")))}
    eps = [json.loads(x) for x in open(os.path.join(out, "meta/episodes.jsonl"))]
    stats = [json.loads(x) for x in open(os.path.join(out, "meta/episodes_stats.jsonl"))]
    arrow = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_(), "string": pa.string()}
    first = 0
    for ep, st, lg, pics in zip(eps, stats, logs, live):
        k, T = ep["episode_index"], ep["length"]
        assert (ep["task"], ep["split"], ep["seed"], ep["index"]) == lg.key and T == lg.length
        t = pq.read_table(os.path.join(out, info["data_path"].format(episode_chunk=0, episode_index=k)))
        assert t.num_rows == T
        for name, f in feats.items():
            if f["dtype"] == "video":
                continue
            want = arrow[f["dtype"]] if f["shape"] == [1] else pa.list_(arrow[f["dtype"]], f["shape"][0])
            assert t.schema.field(name).type == want, name
        col = {n: t.column(n).to_pylist() for n in t.schema.names}
        assert col["frame_index"] == list(range(T)) and col["index"] == list(range(first, first + T))
        np.testing.assert_array_equal(np.float32(col["timestamp"]), np.arange(T, dtype=np.float32) / np.float32(20))
        assert set(col["episode_index"]) == {k} and tasks[col["task_index"][0]] == ep["instruction"]
        # the demonstration leads, and is flagged
        assert ep["demo_length"] == 64 and col["is_demo"] == [True] * 64 + [False] * (T - 64)
        assert col["prompt"][100] == f"Task: {ep['instruction']};\nCurrent Subgoal: {col['subgoal'][100]};\nAction: "
        assert st["stats"]["action"]["count"] == [T] and len(st["stats"]["observation.images.front"]["mean"]) == 3
        for cam in ("front", "wrist"):
            path = os.path.join(out, info["video_path"].format(episode_chunk=0, video_key=f"observation.images.{cam}",
                                                                episode_index=k))
            frames = read_video(path)            # every frame decoded by OpenCV
            assert len(frames) == T and frames[0].shape == (RES, RES, 3)
            # lossy mp4v, but the right pictures in the right order: far closer to its own frame
            shown = pics[cam].astype(int)
            own = np.abs(np.stack(frames) - shown).mean()
            assert own < 6.0 and own < np.abs(np.stack(frames)[::-1] - shown).mean()
        first += T


def test_states_rerender_bit_identical_to_live_frames(recorded, live):
    import jax
    import jax.numpy as jnp
    out, logs, _ = recorded
    ds = open_dataset(out)
    assert ds.format == "states"
    frames = ds.device_source()
    render = jax.jit(frames.render)
    for k, lg in enumerate(logs):
        T = lg.length
        pics = render(frames.tables, jnp.full((1,), k, jnp.int32), jnp.arange(T, dtype=jnp.int32)[None])
        for cam in ("front", "wrist"):
            shown = live[k][cam]
            assert len(np.unique(shown.reshape(T, -1), axis=0)) > T // 4          # the scene moves
            np.testing.assert_array_equal(np.asarray(pics[cam])[0], shown)
    # the compact log: far smaller than the pictures it re-renders (at 256x256, two cameras)
    per_frame = os.path.getsize(os.path.join(out, schema.states_path(0))) / logs[0].length
    assert per_frame * 100 < 2 * 256 * 256 * 3


def test_open_dataset_fields_match_numpy_references(recorded, live):
    out, logs, _ = recorded
    st, lr = open_dataset(out), open_dataset(out, format="lerobot")
    n_roll = [lg.length - lg.demo_length for lg in logs]
    samples = st.samples()
    assert len(samples) == sum(n_roll) and samples[0].tolist() == [0, 64]
    np.testing.assert_array_equal(samples, lr.samples())
    pick = samples[[0, 1, n_roll[0] - 3, n_roll[0] - 1, len(samples) - 1]]
    fs, fl = st.host_fields(pick), lr.host_fields(pick)
    for key in fs:
        assert (np.array_equal(fs[key], fl[key]) if isinstance(fs[key], np.ndarray) else fs[key] == fl[key]), key
    for i, (e, t) in enumerate(pick):
        act = logs[e].arrays["action"]
        ref = np.stack([act[min(t + j, len(act) - 1)] for j in range(20)])
        np.testing.assert_array_equal(fs["actions"][i], ref)
        assert fs["action_is_pad"][i].tolist() == [t + j >= len(act) for j in range(20)]
        np.testing.assert_array_equal(fs["memory_index"][i], np.linspace(0, t, 32).astype(int))
        np.testing.assert_array_equal(fs["state"][i], logs[e].arrays["state"][t])
        parsed = vocab.parse(fs["subgoal"][i], filled=True)
        assert all(0 <= c < 256 for yx in parsed.coords for c in yx)
        assert fs["instruction"][i] == logs[e].instruction and fs["suite"][i] == "Permanence"
    # robot state: the gripper aperture mapped to [-1, 1]; actions: RoboMME's joint action, gripper -1 / 1
    state = np.concatenate([lg.arrays["state"] for lg in logs])
    action = np.concatenate([lg.arrays["action"] for lg in logs])
    assert state[:, 7].min() >= -1 and state[:, 7].max() <= 1 and state[0, 7] > 0.9
    assert set(np.unique(action[:, 7])) <= {-1.0, 1.0}
    stats = st.norm_stats()
    np.testing.assert_allclose(stats["state"]["mean"], state.astype(np.float64).mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["actions"]["q99"], np.quantile(action.astype(np.float64), 0.99, axis=0))
    assert lr.norm_stats() == stats and os.path.exists(os.path.join(out, "meta/norm_stats.json"))
    pics = st.images(pick[:2], fs["memory_index"][:2])
    np.testing.assert_array_equal(pics["front"][1], live[0]["front"][pick[1, 1]])
    np.testing.assert_array_equal(pics["memory"][1], live[0]["front"][fs["memory_index"][1]])


def test_cli_res_is_any_side_the_recorder_renders(tmp_path, capsys):
    """``--res`` takes what ``record`` takes (CPU runs record small frames); too small names the field."""
    from ledger_jax.record.__main__ import parse_args, settings_from
    assert settings_from(parse_args(["--out", "x", "--res", "32"])).res == 32
    assert main(["--tasks", TASK, "--res", "4", "--backend", "cpu", "--no-progress", "--out", str(tmp_path / "r")]) == 2
    assert "field 'res': 4 px is too small" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "r")


def test_bad_input_is_refused(recorded, tmp_path, capsys):
    out, _, _ = recorded
    base = ["--tasks", TASK, "--episodes", "2", "--seeds", "0", "--backend", "cpu", "--no-progress"]
    assert main(base + ["--split", "test", "--out", str(tmp_path / "a")]) == 2
    assert "test split is never recorded" in capsys.readouterr().err
    assert main(["--tasks", "VideoUnmsk", "--out", str(tmp_path / "b")]) == 2
    assert "did you mean 'VideoUnmask'" in capsys.readouterr().err
    assert main(base + ["--split", "tran", "--out", str(tmp_path / "c")]) == 2
    assert "'train'" in capsys.readouterr().err
    assert main(base + ["--out", out]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert main(base + ["--out", out, "--resume", "--seeds", "1"]) == 2
    assert "field 'seeds'" in capsys.readouterr().err
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "x.txt").write_text("x")
    assert main(base + ["--out", str(tmp_path / "foreign")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "a") and not os.path.exists(tmp_path / "c")
    # the key check fails when asked for test episodes themselves
    with pytest.raises(AssertionError, match="key of a test episode"):
        check_not_test([TASK], "test", [0], [3])
    check_not_test([TASK], "train", [0, 7, 42], range(100))
    with pytest.raises(C.ConfigError, match="field 'episodes'"):
        record(Settings(tasks=(TASK,), split="val", episodes=51, seeds=(0,)), str(tmp_path / "d"))


def test_interrupted_commit_is_rolled_back_and_resumed(recorded, runner_for, tmp_path):
    out, logs, _ = recorded
    ds = str(tmp_path / "ds")
    shutil.copytree(out, ds)
    # a crash inside episode 1's commit: its files and meta lines written, info.json not yet
    info = json.load(open(os.path.join(ds, "meta/info.json")))
    info.update(total_episodes=1, total_frames=logs[0].length, total_tasks=1)
    json.dump(info, open(os.path.join(ds, "meta/info.json"), "w"))
    files = [schema.data_path(1), schema.states_path(1)] + [schema.video_path(1, c) for c in schema.CAMERAS]
    json.dump({"episode_index": 1, "files": files, "tasks_before": 1}, open(os.path.join(ds, "meta/commit.json"), "w"))
    att = [x for x in open(os.path.join(ds, "meta/attempts.jsonl")) if json.loads(x)["index"] != 1]
    open(os.path.join(ds, "meta/attempts.jsonl"), "w").writelines(att)
    # readers see the committed episode only
    assert len(open_dataset(ds).episodes) == 1 and len(open_dataset(ds, format="lerobot").samples()) == logs[0].length - 64
    with pytest.raises(C.ConfigError, match="pass --resume"):
        record(SETTINGS, ds, progress=False)
    summary = record(SETTINGS, ds, resume=True, progress=False, runner_for=runner_for)
    assert summary["tasks"][TASK]["attempted"] == 1 and summary["episodes"] == 2
    assert not os.path.exists(os.path.join(ds, "meta/commit.json"))
    again = open_dataset(ds)
    arrs = again.arrays(1)
    for name, a in logs[1].arrays.items():
        np.testing.assert_array_equal(arrs[name], a, err_msg=name)      # the same episode, bit for bit
    assert [e["index"] for e in again.episodes] == [0, 1]
    assert len(open(os.path.join(ds, "meta/tasks.jsonl")).readlines()) == 2
    # nothing left to do: a second resume runs no episode
    assert record(SETTINGS, ds, resume=True, progress=False, runner_for=runner_for)["tasks"][TASK]["attempted"] == 0
    # a corrupt states file is named
    open(os.path.join(ds, schema.states_path(0)), "wb").write(b"not a zip")
    with pytest.raises(DatasetError, match="episode_000000.npz"):
        open_dataset(ds).arrays(0)


def test_frame_cache_gives_the_host_path_frames(recorded, tmp_path, capsys):
    """The frame cache (``python -m ledger_jax.data cache``) is read by ``images`` once complete and
    gives the re-rendered frames bit for bit; a partial or outdated cache is never read."""
    from ledger_jax.data import cache as CA
    from ledger_jax.data.__main__ import main as data_main
    root = str(tmp_path / "ds")
    shutil.copytree(recorded[0], root)
    ds = open_dataset(root)
    samples = ds.samples()[::37]
    fields = ds.host_fields(samples)
    want = ds.images(samples, fields["memory_index"])                    # no cache: re-rendered
    assert CA.open_cache(ds) is None
    assert data_main(["cache", root, "--no-progress"]) == 0
    done = os.path.join(CA.cache_dir(ds), "done.json")
    with open(done) as f:
        assert json.load(f)["written"] == len(ds.episodes)
    ds2 = open_dataset(root)
    assert CA.open_cache(ds2) is not None
    got = ds2.images(samples, fields["memory_index"])
    for cam in ("front", "wrist", "memory"):
        np.testing.assert_array_equal(got[cam], want[cam])
        assert got[cam].std() > 0                                          # real pictures, not zeros
    # a cache that has not written every episode (an interrupted build) is not read
    with open(done, "w") as f:
        json.dump({"layout": CA._layout(ds2), "written": len(ds2.episodes) - 1}, f)
    assert CA.open_cache(open_dataset(root)) is None
    # resuming the build writes the rest and the frames are the same
    CA.build_cache(open_dataset(root), progress=False)
    np.testing.assert_array_equal(open_dataset(root).images(samples, fields["memory_index"])["memory"], want["memory"])


def test_merge_renumbers_episodes_and_keeps_their_arrays(recorded, runner_for, tmp_path, capsys):
    """``python -m ledger_jax.data merge``: a second recording (seed 1) and the fixture's dataset become
    one states dataset whose episodes are the sources' in order, array for array; overlapping episode
    keys and a different resolution are refused, and nothing readable is left behind."""
    from ledger_jax.data.__main__ import main as data_main
    other = str(tmp_path / "seed1")
    record(dataclasses.replace(SETTINGS, seeds=(1,), episodes=1, format="states", batch=1), other, progress=False,
           runner_for=runner_for)
    out = str(tmp_path / "merged")
    assert data_main(["merge", out, recorded[0], other]) == 0
    assert "3 episodes" in capsys.readouterr().out
    ds, a, b = open_dataset(out), open_dataset(recorded[0]), open_dataset(other)
    assert ds.format == "states" and json.load(open(os.path.join(out, schema.INFO_PATH)))["formats"] == ["states"]
    sources = [(a, 0), (a, 1), (b, 0)]
    assert [(e["seed"], e["index"]) for e in ds.episodes] == [(0, 0), (0, 1), (1, 0)]
    assert [e["episode_index"] for e in ds.episodes] == [0, 1, 2]
    for k, (src, e) in enumerate(sources):
        for name, arr in src.arrays(e).items():
            np.testing.assert_array_equal(ds.arrays(k)[name], arr, err_msg=f"episode {k} {name}")
    assert len(ds.samples()) == len(a.samples()) + len(b.samples())
    instructions = list(dict.fromkeys(e["tasks"][0] for src, e in ((s, s.episodes[i]) for s, i in sources)))
    assert [json.loads(x) for x in open(os.path.join(out, schema.TASKS_PATH))] == \
        [{"task_index": i, "task": t} for i, t in enumerate(instructions)]
    att = [json.loads(x) for x in open(os.path.join(out, schema.ATTEMPTS_PATH))]
    assert sorted(x["episode_index"] for x in att if x["status"] == "success") == [0, 1, 2]
    assert json.load(open(os.path.join(out, schema.RECORD_PATH)))["settings"]["seeds"] == [0, 1]
    # the same episodes twice, and a source of another resolution, are refused before anything is written
    assert data_main(["merge", str(tmp_path / "twice"), other, other]) == 2
    assert "is also in" in capsys.readouterr().err and not os.path.exists(tmp_path / "twice")
    odd = str(tmp_path / "odd")
    shutil.copytree(other, odd)
    info = json.load(open(os.path.join(odd, schema.INFO_PATH)))
    json.dump(dict(info, res=64), open(os.path.join(odd, schema.INFO_PATH), "w"))
    assert data_main(["merge", str(tmp_path / "mixed"), other, odd]) == 2
    assert "field 'res'" in capsys.readouterr().err
    assert data_main(["merge", out, other]) == 2                                     # not empty


def test_parallel_recorders_merge_into_one_dataset(tmp_path, capsys):
    """``--workers 2``: two recorder processes (a task each, longest first) and one merged states dataset
    whose episodes are the parts' own, array for array; ``--resume`` records nothing more and merges the
    same episodes again; a second run without ``--resume``, the LeRobot format and 0 workers are refused."""
    from ledger_jax.record.parallel import PARTS_DIR, deal_tasks
    out = str(tmp_path / "par")
    argv = ["--tasks", "PickXtimes,VideoUnmask", "--episodes", "1", "--seeds", "0", "--format", "states",
            "--res", str(RES), "--backend", "cpu", "--batch", "1", "--chunk", str(CHUNK), "--workers", "2",
            "--out", out, "--no-progress"]
    assert deal_tasks(["PickXtimes", "VideoUnmask", "BinFill"], 2) == [["BinFill", "PickXtimes"], ["VideoUnmask"]]
    assert main(argv) == 0
    groups = deal_tasks(["PickXtimes", "VideoUnmask"], 2)
    parts = [open_dataset(os.path.join(out, PARTS_DIR, f"part-{k}")) for k in range(2)]
    assert [p.tasks for p in parts] == groups
    ds = open_dataset(out)
    assert [e["task"] for e in ds.episodes] == [g[0] for g in groups] and ds.format == "states"
    for k, part in enumerate(parts):
        for name, arr in part.arrays(0).items():
            np.testing.assert_array_equal(ds.arrays(k)[name], arr, err_msg=f"episode {k} {name}")
    before = {k: ds.arrays(k)["xpos"].copy() for k in range(2)}
    assert main(argv) == 2 and "pass --resume" in capsys.readouterr().err
    assert main(argv + ["--resume"]) == 0
    again = open_dataset(out)
    assert len(again.episodes) == 2
    for k in range(2):
        np.testing.assert_array_equal(again.arrays(k)["xpos"], before[k])
    att = [json.loads(x) for x in open(os.path.join(out, PARTS_DIR, "part-0", schema.ATTEMPTS_PATH))]
    assert len(att) == 1                                  # the resumed part ran no episode again
    capsys.readouterr()
    assert main(argv[:-5] + ["--workers", "2", "--format", "both", "--out", str(tmp_path / "b")]) == 2
    assert "'states' format only" in capsys.readouterr().err
    assert main(argv[:-4] + ["0", "--out", str(tmp_path / "c")]) == 2
    assert "field 'workers'" in capsys.readouterr().err
    _apart_renders_the_in_step_pixels(again)


def _apart_renders_the_in_step_pixels(ds):
    """Training's ``images="device-apart"``: one program per task's group of rows, compiled at once in
    threads, gives the pixels of ``DeviceFrames.render`` (the in-step path) for a two-task batch."""
    import jax
    from ledger_jax.train.images import ApartImages
    from ledger_jax.train.sharding import make_mesh
    from ledger_jax.train.step import Batch
    frames = ds.device_source()
    groups = frames.groups(4)
    assert len(frames.tasks) == 2 and [n for _, n in groups] == list(frames.counts(4)) and sum(frames.counts(4)) == 4
    assert [a for a, _ in groups] == [0, groups[0][1]]
    by_task = {t: [e["episode_index"] for e in ds.episodes if e["task"] == t] for t in frames.tasks}
    episode = np.asarray([by_task[frames.tasks[i]][0] for i, (_, n) in enumerate(groups) for _ in range(n)], np.int32)
    fr = np.asarray([[5, 0, 2], [9, 0, 4], [3, 0, 1], [12, 3, 6]], np.int32)       # t, then memory frames
    zeros = lambda *s: np.zeros(s, np.int32)
    batch = Batch(tokens=zeros(4, 3), token_mask=zeros(4, 3).astype(bool), actions=zeros(4, 2, 2).astype(np.float32),
                  action_pad=zeros(4, 2).astype(bool), episode=episode, frames=fr)
    tables = jax.device_put(frames.tables)
    images = ApartImages(frames, 4, make_mesh())
    assert images.compile(tables, batch) > 0
    got = images(batch, tables)
    want = jax.jit(frames.render)(tables, episode, fr)
    np.testing.assert_array_equal(np.asarray(got.front), np.asarray(want["front"])[:, 0])
    np.testing.assert_array_equal(np.asarray(got.memory), np.asarray(want["front"])[:, 1:])
    np.testing.assert_array_equal(np.asarray(got.wrist), np.asarray(want["wrist"])[:, 0])
    assert got.episode is None and got.frames is None
    assert len(np.unique(np.asarray(got.front).reshape(4, -1), axis=0)) == 4       # four different frames
    spec = images.image_batch(batch, tables)
    assert (spec.front.shape, spec.memory.shape) == (got.front.shape, got.memory.shape)
