#!/usr/bin/env bash
# The GPU benchmark set, run from the repo root on a GPU machine:
#   bash ledger_jax/bench/gpu_suite.sh [names...]      (no name: all of them, in this order)
#   names: physics physics_nocc policy1 render ledger policy episodes sweep (SWEEP_TASKS, SWEEP_EPISODES,
#   SWEEP_BATCH, SWEEP_LIMIT)
# Installs the carried wheels (.whl/), then runs each benchmark with --json, writing logs and the
# JSON lines to $OUT (or ./gpu_out). Each step has its own time limit so one slow step does not
# eat the others. Exploration groups (solver levers, fused renderer, batches, the paper protocol):
# gpu_explore.sh.
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
source ledger_jax/bench/gpu_common.sh
names=("$@")
has() { [ ${#names[@]} -eq 0 ] && return 0; for n in "${names[@]}"; do [ "$n" = "$1" ] && return 0; done; return 1; }
has physics && run physics_mjx 200 python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --json
has physics_nocc && run physics_mjx_nocc 150 python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --scene cubes12_nocc --json
has policy1 && run policy_gpu_b1_unroll 90 python3 -m ledger_jax.bench policy --config pi05 --batch 1 --unroll-expert --json
has render && run render_mjx 150 python3 -m ledger_jax.bench render --backend mjx --worlds 2048 --res 256 --json
has ledger && run ledger_gpu 90 python3 -m ledger_jax.bench ledger --backend gpu --json
has policy && run policy_gpu 270 python3 -m ledger_jax.bench policy --config pi05 --json
has episodes && run episodes_gpu 300 python3 -m ledger_jax.bench episodes --backend mjx --json
has sweep && run sweep_gpu ${SWEEP_LIMIT:-270} python3 -m ledger_jax.sweep --tasks ${SWEEP_TASKS:-VideoUnmask} --episodes ${SWEEP_EPISODES:-64} \
  --batch ${SWEEP_BATCH:-64} --backend mjx --out "$OUT/sweep" --no-progress
finish
exit 0
