"""Data parallelism + FSDP: two training steps on 4 forced CPU devices give the 1-device losses.

A child process (``XLA_FLAGS=--xla_force_host_platform_device_count=4`` must be set before JAX
starts) runs the jitted step of config ``tiny`` (float32, batch 4, frames rendered inside the
step) on a 1-device mesh and on a 4-device mesh with every divisible parameter, optimiser and
EMA array sharded (FSDP with no size floor), from the same weights and batches; and on the 4-device
mesh with the frames rendered by a program of their own before the step (``images="device-apart"``).
"""
import json
import os
import subprocess
import sys

import numpy as np

SCRIPT = r"""
import json, sys
import jax, numpy as np
from jax.sharding import Mesh
from envs.physics import enable_compilation_cache
from ledger_jax.train import config as TC, data as D, loop as L, sharding as SH, tokenizer as TOK
from policies.pi05 import NormStats, PromptTokenizer
from train_fixture import FixtureDataset

enable_compilation_cache()
ds = FixtureDataset(n_episodes=4)
tcfg = TC.get("tiny").replace(batch=4, steps=2, decay_steps=2, dtype="float32", fsdp=True)
cfg = tcfg.model_config()
feeder = D.Feeder(ds, tcfg, cfg, PromptTokenizer(TOK.SHIPPED_MODEL, cfg.max_token_len), NormStats(ds.norm_stats()),
                  device_images=True, rows=(0, 4))
src = ds.device_source()
out = {"devices": len(jax.devices())}
init = np.concatenate([np.ravel(x) for x in jax.tree.leaves(L.initial_params(tcfg, cfg)[0])])
weights = {}
for n in (1, 4):
    mesh = Mesh(np.asarray(jax.devices()[:n]), (SH.AXIS,))
    first = feeder.batch(0)[0]
    _, _, j_init, j_step = L.compiled(L.step_key(tcfg), cfg, src.render, mesh, 0, L._structure(first))
    state = j_init(*L.initial_params(tcfg, cfg))
    tables = jax.device_put(src.tables, SH.replicated(mesh))
    losses = []
    for s in range(2):
        state, m = j_step(state, SH.global_batch(feeder.batch(s)[0], mesh, tcfg.batch), tables)
        losses.append(float(m["loss"]))
    out[n] = dict(losses=losses, sharded=sum(not x.sharding.is_fully_replicated for x in jax.tree.leaves(state)))
    weights[n] = np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(state["params"])])
# the frames rendered apart from the step (``images="device-apart"``) on the 4-device mesh
from ledger_jax.train import images as IM
mesh = Mesh(np.asarray(jax.devices()[:4]), (SH.AXIS,))
tables = jax.device_put(src.tables, SH.replicated(mesh))
images = IM.ApartImages(src, tcfg.batch, mesh)
first = SH.global_batch(feeder.batch(0)[0], mesh, tcfg.batch)
images.compile(tables, first)
_, _, j_init, j_step = L.compiled(L.step_key(tcfg), cfg, None, mesh, 0, L._structure(images.image_batch(first, tables)))
state = j_init(*L.initial_params(tcfg, cfg))
losses = []
for s in range(2):
    b = images(SH.global_batch(feeder.batch(s)[0], mesh, tcfg.batch), tables)
    state, m = j_step(state, b, None)
    losses.append(float(m["loss"]))
out["apart"] = dict(losses=losses, front_sharded=not b.front.sharding.is_fully_replicated)
out["weights_diff"] = float(np.abs(weights[4] - weights[1]).max())
out["weights_moved"] = float(np.abs(weights[1] - init).max())
print(json.dumps(out))
"""


def test_four_devices_give_the_one_device_losses(tmp_path):
    here = os.path.dirname(os.path.abspath(__file__))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([os.path.dirname(here), here, os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=900,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4
    one, four = out["1"], out["4"]
    assert one["sharded"] == 0 and four["sharded"] > 10      # FSDP really split the state
    np.testing.assert_allclose(four["losses"], one["losses"], rtol=2e-5)
    # the weights after two AdamW steps: equal up to Adam's sign of gradients at float-noise level (an
    # update of ~lr either way), far less than the steps moved them
    assert out["weights_diff"] < out["weights_moved"] / 4
    assert abs(one["losses"][1] - one["losses"][0]) > 1e-4   # step 2 saw updated weights
    # rendered apart from the step, the images split over the 4 devices as the batch is: the same losses
    assert out["apart"]["front_sharded"]
    np.testing.assert_allclose(out["apart"]["losses"], one["losses"], rtol=2e-5)
