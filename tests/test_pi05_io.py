"""pi05 host I/O: orbax checkpoints in openpi's layout, norm stats, the prompt tokenizer, resizing."""
import io
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from policies.pi05 import CheckpointError, NormStats, PromptTokenizer, get_config, load_params, save_params
from policies.pi05.params import MODULATOR_KEY, flatten, init_params_numpy, unflatten
from policies.pi05.policy import resize_images
from policies.pi05.tokenizer import discretize_state, format_prompt


@pytest.fixture(scope="module")
def small_params():
    return init_params_numpy(get_config("small"), 3)


def _assert_trees_equal(a, b):
    fa, fb = flatten(a), flatten(b)
    assert sorted(fa) == sorted(fb)
    for k in fa:
        assert fa[k].dtype == fb[k].dtype, k
        np.testing.assert_array_equal(np.asarray(fa[k], np.float32), np.asarray(fb[k], np.float32), err_msg=k)


@pytest.mark.parametrize("nnx_value", [False, True])
def test_checkpoint_roundtrip_float32(tmp_path, small_params, nnx_value):
    path = tmp_path / "params"
    save_params(path, small_params, nnx_value=nnx_value)
    assert (path / "manifest.ocdbt").exists()  # OCDBT layout, as openpi's params directories
    loaded = load_params(path, get_config("small"))
    _assert_trees_equal(loaded, small_params)


def test_checkpoint_bf16_loads_as_bf16_or_cast(tmp_path, small_params):
    bf = jax.tree.map(lambda x: np.asarray(x).astype(jnp.bfloat16), small_params)
    save_params(tmp_path / "p", bf)
    _assert_trees_equal(load_params(tmp_path / "p", get_config("small")), bf)
    as32 = load_params(tmp_path / "p", get_config("small"), dtype=jnp.float32)
    _assert_trees_equal(as32, jax.tree.map(lambda x: x.astype(np.float32), bf))


def test_modulator_subtree_is_added_or_loaded(tmp_path, small_params):
    cfg = get_config("small")
    save_params(tmp_path / "base", small_params)
    with_mod = load_params(tmp_path / "base", cfg, modulator=True)
    film = with_mod[MODULATOR_KEY]["layers"]["film"]
    assert not np.any(np.asarray(film["kernel"])) and not np.any(np.asarray(film["bias"]))
    # a fine-tuned checkpoint carrying the modulator loads it; plain loading ignores it
    full = init_params_numpy(cfg, 4, modulator=True)
    save_params(tmp_path / "full", full)
    _assert_trees_equal(load_params(tmp_path / "full", cfg, modulator=True), full)
    _assert_trees_equal(load_params(tmp_path / "full", cfg), {k: v for k, v in full.items() if k != MODULATOR_KEY})


def test_mismatched_config_names_first_bad_path(tmp_path, small_params):
    save_params(tmp_path / "p", small_params)
    with pytest.raises(CheckpointError, match=r"'PaliGemma/img/Transformer/encoder_norm/bias' has shape \(16,\), "
                                              r"expected \(32,\)"):
        load_params(tmp_path / "p", get_config("tiny"))


def test_missing_and_extra_parameters(tmp_path, small_params):
    flat = flatten(small_params)
    missing = dict(flat)
    del missing["action_out_proj/bias"]
    save_params(tmp_path / "missing", unflatten(missing))
    with pytest.raises(CheckpointError, match="missing parameter 'action_out_proj/bias'"):
        load_params(tmp_path / "missing", get_config("small"))
    extra = dict(flat, **{"state_proj/kernel": np.zeros((32, 32), np.float32)})
    save_params(tmp_path / "extra", unflatten(extra))
    with pytest.raises(CheckpointError, match="unexpected parameter 'state_proj/kernel'"):
        load_params(tmp_path / "extra", get_config("small"))


def test_not_a_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_params(tmp_path / "nope", get_config("small"))
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("hello")
    with pytest.raises(CheckpointError, match="junk"):
        load_params(tmp_path / "junk", get_config("small"))


# orbax's failed restore closes its asyncio loop while tensorstore still has reads in flight; their
# completion callbacks then call ``loop.call_soon_threadsafe`` on the closed loop from a C++ thread
# (an unraisable 'Event loop is closed', harmless: nothing is read or lost). The test waits a second
# so the callbacks land inside it rather than in the tests after it, and ignores just that warning.
@pytest.mark.filterwarnings("ignore:Exception ignored in:pytest.PytestUnraisableExceptionWarning")
def test_corrupted_array_data(tmp_path, small_params):
    import shutil
    import time
    save_params(tmp_path / "p", small_params)
    shutil.rmtree(tmp_path / "p" / "ocdbt.process_0" / "d")  # the array data; metadata stays
    with pytest.raises(CheckpointError, match="could not be read"):
        load_params(tmp_path / "p", get_config("small"))
    time.sleep(1.0)


def _stats():
    rng = np.random.default_rng(0)
    q01 = rng.uniform(-2, 0, 8)
    return {"state": {"mean": [0.0] * 8, "std": [1.0] * 8, "q01": q01.tolist(), "q99": (q01 + rng.uniform(1, 3, 8)).tolist()},
            "actions": {"mean": [0.0] * 8, "std": [1.0] * 8, "q01": q01.tolist(), "q99": (q01 + 2.0).tolist()}}


def test_norm_stats_quantile_formula(tmp_path):
    d = tmp_path / "assets" / "robomme"
    d.mkdir(parents=True)
    (d / "norm_stats.json").write_text(json.dumps({"norm_stats": _stats()}))
    ns = NormStats.load(d)
    s = _stats()["state"]
    x = np.random.default_rng(1).normal(size=(4, 8)).astype(np.float32)
    q01, q99 = np.array(s["q01"], np.float32), np.array(s["q99"], np.float32)
    np.testing.assert_allclose(ns.normalize("state", x), (x - q01) / (q99 - q01 + 1e-6) * 2 - 1, rtol=1e-6)
    y = np.random.default_rng(2).uniform(-1, 1, (4, 32)).astype(np.float32)
    un = ns.unnormalize("actions", y)
    a01, a99 = np.array(_stats()["actions"]["q01"], np.float32), np.array(_stats()["actions"]["q99"], np.float32)
    np.testing.assert_allclose(un[:, :8], (y[:, :8] + 1) / 2 * (a99 - a01 + 1e-6) + a01, rtol=1e-6)
    np.testing.assert_array_equal(un[:, 8:], y[:, 8:])  # beyond the stats: pass-through, as openpi


def test_norm_stats_errors(tmp_path):
    with pytest.raises(ValueError, match="'actions' has no 'q01'"):
        NormStats({"state": {"q01": [0], "q99": [1]}, "actions": {"mean": [0]}})
    (tmp_path / "norm_stats.json").write_text("{}")
    with pytest.raises(ValueError, match="norm_stats"):
        NormStats.load(tmp_path)


@pytest.fixture(scope="module")
def sp_model(tmp_path_factory):
    """A tiny sentencepiece model trained here (the PaliGemma one cannot be downloaded)."""
    import sentencepiece as spm
    text = ["Task: pick up the red cube; Current Subgoal: place it on the green target, State: 12 255 0 7;",
            "Action: press the button then stop the cube 0 1 2 3 4 5 6 7 8 9 move backward right left"] * 50
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(text), model_writer=buf, vocab_size=60,
                                   character_coverage=1.0, model_type="unigram")
    path = tmp_path_factory.mktemp("sp") / "tok.model"
    path.write_bytes(buf.getvalue())
    return str(path)


def test_discretize_state_matches_openpi_bins():
    x = np.array([-1.5, -1.0, -0.999, 0.0, 0.5, 0.9999, 1.0, 2.0])
    np.testing.assert_array_equal(discretize_state(x), [-1, 0, 0, 128, 192, 255, 255, 255])


def test_prompt_format_and_tokens(sp_model):
    import sentencepiece as spm
    tok = PromptTokenizer(sp_model, max_len=128)
    state = np.array([0.0, -1.0, 0.999, 0.5])
    prompt = format_prompt("pick_up the red cube\n", " place it on the green target ", state)
    assert prompt == ("Task: pick up the red cube;\nCurrent Subgoal: place it on the green target, "
                      "State: 128 0 255 192;\nAction: ")
    ids, mask = tok.tokenize("pick_up the red cube\n", " place it on the green target ", state)
    sp = spm.SentencePieceProcessor(model_file=sp_model)
    want = sp.encode(prompt, add_bos=True)
    assert ids.shape == (128,) and 5 < len(want) < 128 and mask.sum() == len(want)
    np.testing.assert_array_equal(ids[: len(want)], want)
    assert not ids[len(want):].any() and not mask[len(want):].any()
    short = PromptTokenizer(sp_model, max_len=5).tokenize("pick up the red cube", "", state)
    np.testing.assert_array_equal(short[0], sp.encode(format_prompt("pick up the red cube", "", state), add_bos=True)[:5])
    assert short[1].all()


def test_tokenizer_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="paligemma_tokenizer"):
        PromptTokenizer(tmp_path / "none.model", 10)


def test_resize_256_to_224():
    const = np.full((1, 256, 256, 3), 200, np.uint8)
    out = np.asarray(resize_images(const, 224))
    assert out.shape == (1, 224, 224, 3)
    np.testing.assert_allclose(out, 200 / 255 * 2 - 1, atol=1e-6)
    ramp = np.broadcast_to(np.arange(256, dtype=np.uint8)[None, None, :, None], (1, 256, 256, 3))
    got = np.asarray(resize_images(np.ascontiguousarray(ramp), 224))[0, 100, :, 0]
    want = ((np.arange(224) + 0.5) * 256 / 224 - 0.5)  # linear resampling of a ramp keeps it linear
    np.testing.assert_allclose((got + 1) / 2 * 255, np.round(want), atol=1.01)
