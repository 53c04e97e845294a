#!/usr/bin/env bash
# Sensitivity runs on the GPU machine (what the contact budget and the renderer's culling knobs
# cost): bash ledger_jax/bench/gpu_explore.sh [groups...]   groups: physics render policy
# Same set-up as gpu_suite.sh (carried wheels, logs + JSON lines under $OUT).
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
source ledger_jax/bench/gpu_common.sh
g=("$@"); want() { [ ${#g[@]} -eq 0 ] && return 0; for n in "${g[@]}"; do [ "$n" = "$1" ] && return 0; done; return 1; }
P="python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 2 --json"
if want physics; then
  run phys_k-1 150 $P --max-geom-pairs -1
  for k in 16 8; do run phys_k$k 120 $P --max-geom-pairs $k; done
  run phys_binfill_k16 120 $P --scene binfill
fi
R="python3 -m ledger_jax.bench render --backend mjx --res 256 --json"
if want render; then
  run rend_base 90 $R --worlds 2048
  run rend_pairs 90 $R --worlds 2048 --cull pairs
  run rend_pairs_w8192 120 $R --worlds 8192 --cull pairs
  run rend_pairs_t16 90 $R --worlds 2048 --cull pairs --tile 16
  run rend_pairs_t4 90 $R --worlds 2048 --cull pairs --tile 4
  run rend_pairs_noshadow 90 $R --worlds 2048 --cull pairs --no-shadows
  run rend_first 90 $R --worlds 2048 --select first
fi
if want policy; then
  run policy_b1 90 python3 -m ledger_jax.bench policy --config pi05 --batch 1 --unroll-expert --json
fi
finish
exit 0
