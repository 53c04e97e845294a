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
  run phys_k16 120 $P --max-geom-pairs 16
  run phys_binfill_k16 120 $P --scene binfill
fi
R="python3 -m ledger_jax.bench render --backend mjx --res 256 --json"
if want render; then
  run rend_base 90 $R --worlds 2048
  run rend_pairs 90 $R --worlds 2048 --cull pairs
  run rend_pairs_w8192 120 $R --worlds 8192 --cull pairs
  run rend_pairs_t16 90 $R --worlds 2048 --cull pairs --tile 16
  run rend_pairs_noshadow 90 $R --worlds 2048 --cull pairs --no-shadows
fi
if want policy; then
  PB="python3 -m ledger_jax.bench policy --config pi05 --batch 1 --json"
  run policy_b1_unroll 90 $PB --unroll-expert
  # CUDA graphs around loops too (kernel-launch overhead of the 10 denoising steps at B=1)
  XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
    run policy_b1_graphs 90 $PB
  XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
    run policy_b1_graphs_unroll 90 $PB --unroll-expert
fi
finish
exit 0
