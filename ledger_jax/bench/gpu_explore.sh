#!/usr/bin/env bash
# Sensitivity runs on the GPU machine (what the contact budget and the renderer's culling knobs
# cost): bash ledger_jax/bench/gpu_explore.sh [groups...]
#   groups: physics render policy (sessions 1-2); solver render2 policy2 loop batch mps objmem1-3 (run 4's plan);
#   latency solver2 mpsphys objwarm objmem render3 (session 4, run in the order named; OBJ_TASKS="A B" narrows objwarm/objmem)
#   paper (session 5: the paper protocol; PAPER_WORKERS, PAPER_MPS=1, PAPER_XLA, PAPER_ARGS)
#   repro (session 6: the same episodes twice, plain and with deterministic XLA ops; REPRO_TASKS)
#   batchfit (session 7: batches above 1024, each stopped after BATCH_S s; BATCHES)
#   solver3 render4 (session 9: MJX's contact-point cap; the renderer's pair-list layout vs --legacy-lists)
#   solver4 (after run 9: a profile of the capped step, then pair budget 8, dense, CG, cap 56)
#   render6 render6b solver5 (session 10: the fused Pallas render kernel vs XLA, its variants; solver4's
#   levers, the run-9 best first); s12 (session 12: fused vs XLA render in one process, a batch of 8,192, one call);
#   s13 (s12 without its VideoUnmask render, the batch first, for a call with less time);
#   s25r s25p (after run 10: VideoUnmask's render profiled on both paths + the fused GPU test; the CG rows)
#   s25g s25t (session 25: the fused kernel's vector shadow search vs XLA on 3 scenes + its GPU test, the
#   block implicit solve vs the full one; then every task scene's front camera, fused vs XLA)
#   s26a s26b (after run 11: the 8 task scenes not timed yet; the 6 timed only on an H200, for an H100)
# Same set-up as gpu_suite.sh (carried wheels, logs + JSON lines under $OUT).
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
source ledger_jax/bench/gpu_common.sh
g=("$@")   # groups to run, in this order (none: every group)
pack_dirs() {  # sweep output folders -> one .tgz each (the device tool returns at most 8 files); after each run
  for d in "$OUT"/loop_* "$OUT"/batch_* "$OUT"/workers_* "$OUT"/paper_run "$OUT"/repro_[pd]*_[ab]; do
    [ -d "$d" ] && (cd "$OUT" && tar czf "$(basename "$d").tgz" "$(basename "$d")" && rm -rf "$d")
  done
}
P="python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 2 --json"
grp_physics() {
  run phys_k-1 150 $P --max-geom-pairs -1
  run phys_k16 120 $P --max-geom-pairs 16
  run phys_binfill_k16 120 $P --scene binfill
}
R="python3 -m ledger_jax.bench render --backend mjx --res 256 --json"
grp_render() {
  run rend_base 90 $R --worlds 2048
  run rend_pairs 90 $R --worlds 2048 --cull pairs
  run rend_pairs_w8192 120 $R --worlds 8192 --cull pairs
  run rend_pairs_t16 90 $R --worlds 2048 --cull pairs --tile 16
  run rend_pairs_noshadow 90 $R --worlds 2048 --cull pairs --no-shadows
}
grp_policy() {
  PB="python3 -m ledger_jax.bench policy --config pi05 --batch 1 --json"
  run policy_b1_unroll 90 $PB --unroll-expert
  # CUDA graphs around loops too (kernel-launch overhead of the 10 denoising steps at B=1)
  XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
    run policy_b1_graphs 90 $PB
  XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
    run policy_b1_graphs_unroll 90 $PB --unroll-expert
}
# ---- next session's open questions (BENCHMARKS.md, run 4)
grp_solver() {   # solver settings: baseline in the same run
  run phys_i4 90 $P
  run phys_i2 90 $P --iterations 2 --ls-iterations 4
  run phys_i3 90 $P --iterations 3 --ls-iterations 4
  run phys_i2_32k 150 python3 -m ledger_jax.bench physics --backend mjx --worlds 32768 --steps 10 --repeats 1 \
    --iterations 2 --ls-iterations 4 --json
}
grp_render2() {
  run rend_t8 90 $R --worlds 2048
  run rend_t16 90 $R --worlds 2048 --tile 16
  run rend_t32 90 $R --worlds 2048 --tile 32
  run rend_t16_w8192 200 $R --worlds 8192 --tile 16 --iters 2
}
grp_policy2() {  # the fused loop at B = 128 (the throughput target) and B = 1 again
  run policy_fused_b128 300 python3 -m ledger_jax.bench policy --config pi05 --batch 1,128 \
    --variants "base;fused+unroll" --json
  # the memcpys left in the fused loop (run 4 profile): per-step weight slices, prefix-KV concatenation
  run policy_split_b1 240 python3 -m ledger_jax.bench policy --config pi05 --batch 1 \
    --variants "fused+unroll;fused+split;fused+split+sattn;fused+unroll+sattn" --profile /tmp/prof_split --json
}
grp_loop() {     # closed-loop step latency at 150 slots: XLA command buffers around MJX's loops
  S="python3 -m ledger_jax.sweep --tasks PickXtimes --episodes 50 --seeds 7,42,0 --batch 150 --backend mjx --no-progress"
  run loop_base 240 $S --out "$OUT/loop_base"
  XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL" \
    run loop_graphs 240 $S --out "$OUT/loop_graphs"
}
grp_batch() {    # episodes/hour at large batches (one task, continuous batching)
  run batch_1024 300 python3 -m ledger_jax.sweep --tasks PickXtimes --episodes 1024 --batch 1024 --backend mjx \
    --no-progress --out "$OUT/batch_1024"
  run batch_4096 420 python3 -m ledger_jax.sweep --tasks PickXtimes --episodes 4096 --batch 4096 --backend mjx \
    --no-progress --out "$OUT/batch_4096"
}
grp_batchfit() { # the largest batch that fits (session 7): one task, BATCHES (default 4096 8192), WAVES
  # batches of episodes each (default 2: the second wave refills the slots, continuous batching), each
  # stopped by SIGTERM after BATCH_S s (default 170; the sweep stops at a chunk boundary and keeps its
  # files); results.json's metadata.timing has peak device bytes, device vs host seconds, slot steps/s
  for b in ${BATCHES:-4096 8192}; do
    run "batch_$b" "${BATCH_S:-170}" python3 -m ledger_jax.sweep --tasks PickXtimes --episodes $(( ${WAVES:-2} * b )) --batch "$b" \
      --backend mjx --no-progress --out "$OUT/batch_$b"
    python3 - "$OUT/batch_$b/results.json" <<'PY' 2>&1 | tee -a "$OUT/summary.txt"
import json, sys
m = json.load(open(sys.argv[1]))["metadata"]
print(json.dumps({"batch_timing": m.get("timing"), "throughput": m.get("throughput")}))
PY
  done
}
grp_mps() {      # workers sharing one GPU: time-sliced (run 4) vs CUDA MPS (kernels of the
  # processes run concurrently). MPS is a user-space daemon; it is stopped again at the end.
  W="python3 -m ledger_jax.sweep --tasks PickXtimes,SwingXtimes,PatternLock,RouteStick --episodes 50 --seeds 7,42,0 \
     --backend mjx --workers 4 --no-progress"
  run workers_plain 300 $W --out "$OUT/workers_plain"
  if command -v nvidia-cuda-mps-control >/dev/null; then
    export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps_pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps_log
    mkdir -p $CUDA_MPS_PIPE_DIRECTORY $CUDA_MPS_LOG_DIRECTORY && nvidia-cuda-mps-control -d \
      && run workers_mps 300 $W --out "$OUT/workers_mps"
    echo quit | nvidia-cuda-mps-control
  else
    echo "=== workers_mps: skipped (no nvidia-cuda-mps-control)" | tee -a "$OUT/summary.txt"
  fi
}
# ---- session 4: step latency at the closed loop's batch (150 worlds), CUDA MPS, issue 4 clean
GRAPHS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
L="python3 -m ledger_jax.bench physics --backend mjx --worlds 150 --steps 100 --repeats 2 --json"
grp_latency() {  # per-substep latency where the closed loop runs (150 slots): baseline first
  run lat_base 120 $L
  XLA_FLAGS="$GRAPHS" run lat_graphs 120 $L
  run lat_i2 120 $L --iterations 2 --ls-iterations 4
  run lat_dense 120 $L --jacobian dense
  [ -n "${LAT_ALL:-}" ] && XLA_FLAGS="$GRAPHS" run lat_graphs_i2 120 $L --iterations 2 --ls-iterations 4
}
grp_solver2() {  # throughput at 8192 worlds: the mass-matrix layout and the CG solver (baseline first)
  run s2_base 90 $P
  run s2_dense 90 $P --jacobian dense
  run s2_cg4 90 $P --solver cg --iterations 4 --ls-iterations 8
  run s2_cg8 90 $P --solver cg --iterations 8 --ls-iterations 8
  run s2_dense_i2 90 $P --jacobian dense --iterations 2 --ls-iterations 4
  run s2_elliptic 90 $P --cone elliptic
}
grp_solver3() {  # session 9: MJX's contact-point cap (max_contact_points) at 8192 worlds, baseline first
  local Q="python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 1 --json"
  run s3_base 90 $Q
  run s3_cap64 90 $Q --max-contact-points 64
  [ -n "${S3_ALL:-}" ] && run s3_i2 90 $Q --iterations 2 --ls-iterations 4
  run s3_cap64_i2 90 $Q --max-contact-points 64 --iterations 2 --ls-iterations 4
  [ -n "${S3_ALL:-}" ] && run s3_cap64_i2_dense 90 $Q --max-contact-points 64 --iterations 2 --ls-iterations 4 --jacobian dense
  [ -n "${S3_ALL:-}" ] && run s3_cap64_cg 90 $Q --max-contact-points 64 --solver cg --iterations 4 --ls-iterations 8
  run s3_cap64_i2_16k 120 python3 -m ledger_jax.bench physics --backend mjx --worlds 16384 --steps 10 --repeats 1 \
    --max-contact-points 64 --iterations 2 --ls-iterations 4 --json
}
grp_solver4() {  # next after run 9: what bounds the capped step (profile), then the levers left, at 8192 worlds
  local Q="python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 1 --max-contact-points 64 --json"
  run s4_cap64_i2_prof 120 $Q --iterations 2 --ls-iterations 4 --profile /tmp/prof_s4
  run s4_cap64_i2_gp8 90 $Q --iterations 2 --ls-iterations 4 --max-geom-pairs 8
  run s4_cap64_i2_dense 90 $Q --iterations 2 --ls-iterations 4 --jacobian dense
  run s4_cap64_cg 90 $Q --solver cg --iterations 4 --ls-iterations 8
  run s4_cap56_i2 90 python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 1 \
    --max-contact-points 56 --iterations 2 --ls-iterations 4 --json
}
grp_render6() {  # session 10: the fused Pallas kernel (envs/render/fused.py) vs the XLA batch path, 2048 worlds
  local R="python3 -m ledger_jax.bench render --backend mjx --res 256 --json --worlds 2048 --iters 3 --path batch"
  run r6_fused_t16 100 $R --tile 16 --impl fused
  run r6_xla_t16 100 $R --tile 16
  run r6_gpu_test 150 python3 -m pytest -q -m gpu tests/test_render.py -k "fused and VideoUnmask" -p no:cacheprovider
  run r6_gpu_test2 150 python3 -m pytest -q -m gpu tests/test_render.py -k "fused and PatternLock" -p no:cacheprovider
}
grp_render6b() {  # the fused kernel's tile and warp variants, its profile
  local R="python3 -m ledger_jax.bench render --backend mjx --res 256 --json --worlds 2048 --iters 3 --path batch"
  run r6_fused_t8 100 $R --tile 8 --impl fused
  run r6_fused_t32 100 $R --tile 32 --impl fused --num-warps 8
  run r6_fused_t16_w8 100 $R --tile 16 --impl fused --num-warps 8
  run r6_fused_t16_prof 100 $R --tile 16 --impl fused --profile /tmp/prof_r6
}
grp_solver5() {  # session 10: solver4's levers; the baseline, then its profile (what bounds the capped step), then the levers
  local Q="python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 1 --max-contact-points 64 --json"
  run s5_cap64_i2 90 $Q --iterations 2 --ls-iterations 4
  run s5_cap64_i2_prof 120 $Q --iterations 2 --ls-iterations 4 --profile /tmp/prof_s5
  run s5_cap64_i2_gp8 90 $Q --iterations 2 --ls-iterations 4 --max-geom-pairs 8
  run s5_cap64_cg 90 $Q --solver cg --iterations 4 --ls-iterations 8
  run s5_cap56_i2 90 python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 1 \
    --max-contact-points 56 --iterations 2 --ls-iterations 4 --json
  run s5_cap64_i2_dense 90 $Q --iterations 2 --ls-iterations 4 --jacobian dense
  run s5_cap64_i2_elliptic 90 $Q --iterations 2 --ls-iterations 4 --cone elliptic   # 3 rows a contact, not 4
}
grp_s12a() {  # the fused kernel vs the XLA batch path in one process (--impl both: both timed, their pictures
  # compared), library scene, 2048 worlds: the first run of s12, alone a call of ~4 minutes
  run r6_both_t16 150 python3 -m ledger_jax.bench render --backend mjx --res 256 --json --worlds 2048 --iters 3 \
    --tile 16 --impl both
}
grp_s12() {  # session 12, one short call: s12a, the same on a task scene, then one batch of 8,192 slots
  # (PickXtimes, 8,192 episodes) given the rest of the deadline less 25 s when 150 s or more are left
  grp_s12a
  run r6_both_t16_video 120 python3 -m ledger_jax.bench render --backend mjx --res 256 --json --worlds 2048 \
    --iters 3 --tile 16 --impl both --scene VideoUnmask
  local left=$(( DEADLINE - SECONDS - 25 ))
  [ "$left" -ge 150 ] && BATCHES=8192 WAVES=1 BATCH_S=$left grp_batchfit
  return 0
}
grp_s13() {  # session 13, a smaller call: one batch of 8,192 slots (PickXtimes, 8,192 episodes) given the
  # deadline less 175 s, then s12a (its 150 s) with what is left
  local left=$(( DEADLINE - SECONDS - 175 ))
  [ "$left" -ge 150 ] && BATCHES=8192 WAVES=1 BATCH_S=$left grp_batchfit
  grp_s12a
  return 0
}
grp_s25r() {  # after run 10 (session 24): what bounds VideoUnmask (fused 59k vs XLA 56k frames/s), both
  # paths profiled, then the GPU-marked fused-kernel test on the task scenes (~6 minutes)
  local R="python3 -m ledger_jax.bench render --backend mjx --res 256 --json --worlds 2048 --iters 3 --path batch --tile 16 --scene VideoUnmask"
  run r7_video_fused_prof 120 $R --impl fused --profile /tmp/prof_r7_fused
  run r7_video_xla_prof 120 $R --profile /tmp/prof_r7_xla
  run r6_gpu_test 150 python3 -m pytest -q -m gpu tests/test_render.py -k "fused and VideoUnmask" -p no:cacheprovider
}
grp_s25p() {  # after run 10: the CG rows that ran past their slots, then the physics bench's GPU
  # test; the baseline first (the best Newton setting, cap 64 with 2 / 4), ~7 minutes
  local Q="python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 1 --max-contact-points 64 --json"
  run s6_ref 120 $Q --iterations 2 --ls-iterations 4
  run s6_cg 120 $Q --solver cg --iterations 4 --ls-iterations 8
  run s6_cg_i2 120 $Q --solver cg --iterations 2 --ls-iterations 4
  run s6_cg_gp8 120 $Q --solver cg --iterations 4 --ls-iterations 8 --max-geom-pairs 8
  run s6_gpu_test 120 python3 -m pytest -q -m gpu tests/test_bench_tools.py -k physics -p no:cacheprovider
}
grp_s25g() {  # session 25 (~7 min): the fused kernel with its vector shadow search against the XLA batch
  # path (same process, --impl both) on the library and two task scenes, its GPU-marked test; then the
  # physics step's implicit solve per tree block against the full nv x nv one (baseline first), on
  # the two best settings of run 10 / call 1 of run 11
  local R="python3 -m ledger_jax.bench render --backend mjx --res 256 --json --worlds 2048 --iters 3 --tile 16 --impl both"
  run g_render3 150 $R --scene library,VideoUnmask,PatternLock
  run g_fused_test 120 python3 -m pytest -q -m gpu tests/test_render.py -k fused -p no:cacheprovider
  local Q="python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 1 --max-contact-points 64 --json"
  run g_newton_full 100 $Q --iterations 2 --ls-iterations 4 --implicit full
  run g_newton_blocks 100 $Q --iterations 2 --ls-iterations 4
  run g_cg_gp8_full 100 $Q --solver cg --iterations 4 --ls-iterations 8 --max-geom-pairs 8 --implicit full
  run g_cg_gp8_blocks 100 $Q --solver cg --iterations 4 --ls-iterations 8 --max-geom-pairs 8
}
grp_s25t() {  # session 25 (~40 s a scene): every task scene's front camera (or those in $TASKS_RENDER,
  # comma-separated), fused vs XLA in one process (a JSON line per scene in the log as each finishes)
  local R="python3 -m ledger_jax.bench render --backend mjx --res 256 --json --worlds 2048 --iters 3 --tile 16 --impl both"
  local T=${TASKS_RENDER:-$(python3 -c "from envs import TASKS; print(','.join(TASKS))")}
  run t_render_tasks 540 $R --scene "$T"
}
grp_s26a() {  # after run 11 (~7 min): the task scenes call 5 of run 11 did not reach (fewest geoms)
  TASKS_RENDER=RouteStick,InsertPeg,VideoPlaceOrder,VideoPlaceButton,SwingXtimes,PickXtimes,StopCube,MoveCube grp_s25t
}
grp_s26b() {  # after run 11 (~6 min): the task scenes run 11 timed on an H200 only (run on an H100)
  TASKS_RENDER=ButtonUnmask,ButtonUnmaskSwap,VideoUnmaskSwap,BinFill,VideoRepick,PickHighlight grp_s25t
}
conc() {  # name, n, command...: n copies at once; each prints its own JSON line
  local name=$1 n=$2; shift 2
  local left=$(( DEADLINE - SECONDS )) lim=200
  if [ "$left" -lt 60 ]; then echo "=== $name: skipped (deadline)" | tee -a "$OUT/summary.txt"; return; fi
  [ "$lim" -gt "$left" ] && lim=$left
  echo "=== $name: $n x $*" | tee -a "$OUT/summary.txt"
  local t0=$(date +%s)
  for i in $(seq 1 "$n"); do timeout "$lim" "$@" > "$OUT/${name}_$i.log" 2>&1 & done; wait
  echo "wall=$(( $(date +%s) - t0 ))s" | tee -a "$OUT/summary.txt"
  for i in $(seq 1 "$n"); do grep '^{' "$OUT/${name}_$i.log" | tail -1 | tee -a "$OUT/summary.txt"; done
}
mps_on() {   # CUDA MPS (kernels of several processes run at once); 1 if the daemon is not available
  command -v nvidia-cuda-mps-control >/dev/null || {
    echo "=== MPS: not available (no nvidia-cuda-mps-control: $(ls /usr/bin | grep -i mps | tr '\n' ' '))" | tee -a "$OUT/summary.txt"; return 1; }
  export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps_pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps_log
  mkdir -p $CUDA_MPS_PIPE_DIRECTORY $CUDA_MPS_LOG_DIRECTORY && nvidia-cuda-mps-control -d && sleep 1
}
mps_off() { echo quit | nvidia-cuda-mps-control; sleep 2; unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY; }
grp_mpsphys() {  # 4 processes at 150 worlds each: time-sliced vs CUDA MPS (aggregate steps/s)
  L4="python3 -m ledger_jax.bench physics --backend mjx --worlds 150 --steps 150 --repeats 1 --json"
  conc conc4_plain 4 $L4
  if mps_on; then conc conc4_mps 4 $L4; mps_off; fi
}
grp_paper() {  # the paper protocol (2400 episodes), workers sharing the card until the deadline;
  # PAPER_WORKERS (default 8), PAPER_XLA: XLA_FLAGS for the workers, PAPER_ARGS: more sweep flags
  # (e.g. --mps off). Since session 6 the sweep starts CUDA MPS itself (--mps auto); PAPER_MPS=1
  # starts the script's own daemon instead (the sweep then records mps "external").
  local on=0
  [ -n "${PAPER_MPS:-}" ] && mps_on && on=1
  XLA_FLAGS="${PAPER_XLA:-}" run paper_run 600 python3 -m ledger_jax.sweep --config paper --backend mjx \
    --workers "${PAPER_WORKERS:-8}" --no-progress --out "$OUT/paper_run" ${PAPER_ARGS:-}
  [ $on = 1 ] && mps_off
  grep -h "episodes in\|this run" "$OUT/paper_run.log" | tail -3 | tee -a "$OUT/summary.txt"
}
grp_repro() {   # GPU reproducibility: the same episodes twice, plain and with deterministic XLA ops,
  # 4 sweeps at once under MPS; then per-episode differences (bench compare). REPRO_TASKS narrows.
  local T=${REPRO_TASKS:-InsertPeg} on=0 t0
  mps_on && on=1
  RS="python3 -m ledger_jax.sweep --tasks $T --episodes ${REPRO_EPISODES:-50} --seeds ${REPRO_SEEDS:-7,42,0} --backend mjx --mps off --no-progress"
  echo "=== repro: 4 x $RS (2 plain, 2 with --xla_gpu_deterministic_ops=true)" | tee -a "$OUT/summary.txt"
  t0=$(date +%s)
  for v in plain_a plain_b; do timeout $(( ${REPRO_S:-DEADLINE - SECONDS - 20} )) $RS --out "$OUT/repro_$v" > "$OUT/repro_$v.log" 2>&1 & done
  for v in det_a det_b; do XLA_FLAGS="--xla_gpu_deterministic_ops=true" timeout $(( ${REPRO_S:-DEADLINE - SECONDS - 20} )) \
    $RS --out "$OUT/repro_$v" > "$OUT/repro_$v.log" 2>&1 & done; wait
  echo "wall=$(( $(date +%s) - t0 ))s" | tee -a "$OUT/summary.txt"
  [ $on = 1 ] && mps_off
  for v in plain_a plain_b det_a det_b; do grep -h "episodes in" "$OUT/repro_$v.log" | tail -1 | sed "s/^/$v: /" | tee -a "$OUT/summary.txt"; done
  for p in plain det; do python3 -m ledger_jax.bench compare "$OUT/repro_${p}_a" "$OUT/repro_${p}_b" --json \
    > "$OUT/repro_cmp_$p.log" 2>&1; sed "s/^/$p: /" "$OUT/repro_cmp_$p.log" | tee -a "$OUT/summary.txt"; done
  for v in plain_a plain_b det_a det_b; do rm -rf "$OUT/repro_$v"/episodes.part-* ; done
}
OBJ=${OBJ_TASKS:-"VideoUnmask ButtonUnmask VideoUnmaskSwap ButtonUnmaskSwap PickHighlight VideoRepick VideoPlaceButton VideoPlaceOrder"}
grp_objwarm() {  # compile the 8 tasks' programs at once (host cores) into the persistent cache
  echo "=== objwarm: compile-only x $(echo $OBJ | wc -w)" | tee -a "$OUT/summary.txt"
  t0=$(date +%s)
  for t in $OBJ; do timeout 300 python3 -m ledger_jax.bench episodes --backend mjx --episodes 50 --compile-only \
      --tasks "$t" > "$OUT/warm_$t.log" 2>&1 & done; wait
  echo "wall=$(( $(date +%s) - t0 ))s" | tee -a "$OUT/summary.txt"
  grep -h '^\[row' "$OUT"/warm_*.log | tee -a "$OUT/summary.txt"
}
grp_objmem() {   # then one task at a time (clean device): the CPU table's command, per task
  for t in $OBJ; do run "ep_$t" 200 python3 -m ledger_jax.bench episodes --backend mjx --episodes 50 --json --tasks "$t"; done
}
E="python3 -m ledger_jax.bench episodes --backend mjx --episodes 50 --json"
# issue 4's GPU episodes/s (the CPU table's command): ~2-3 min per task with its compile; each task's
# row is printed as a '[row] {json}' line as soon as it is done
grp_render3() {  # render_batch vs vmap(render) in the same process (bench default --path both), + profile
  run rend3_t8 150 $R --worlds 2048 --iters 3
  run rend3_t16 150 $R --worlds 2048 --iters 3 --tile 16 --profile /tmp/prof_rend16
  run rend3_t16_8k 240 $R --worlds 8192 --iters 2 --tile 16 --path batch
}
grp_render4() {  # session 9 (~5 min): the pair lists' new layout (unused slots skipped by the scatters, two-level
  # prefix count, elementwise light-space projection) vs the layout before it (--legacy-lists: same pictures),
  # baseline first: the old default (tile 8, old layout), then tile 16 (a candidate default), 2048 worlds
  run rend4_t8_legacy 60 $R --worlds 2048 --iters 3 --path per-world --tile 8 --legacy-lists
  run rend4_t16_legacy 60 $R --worlds 2048 --iters 3 --path per-world --tile 16 --legacy-lists
  run rend4_t8 60 $R --worlds 2048 --iters 3 --path per-world --tile 8
  run rend4_t16 60 $R --worlds 2048 --iters 3 --path per-world --tile 16 --profile /tmp/prof_rend4_t16
  run rend4_t16_batch 60 $R --worlds 2048 --iters 3 --path batch --tile 16
}
grp_objmem1() { run episodes_a 560 $E --tasks VideoUnmask,ButtonUnmask,VideoUnmaskSwap; }
grp_objmem2() { run episodes_b 560 $E --tasks ButtonUnmaskSwap,PickHighlight,VideoRepick; }
grp_objmem3() { run episodes_c 400 $E --tasks VideoPlaceButton,VideoPlaceOrder; }
ALL="physics render policy solver render2 policy2 loop batch batchfit mps latency solver2 solver3 solver4 mpsphys objwarm objmem objmem1 objmem2 objmem3 render3 render4 render6 render6b solver5 s12 s12a s13 s25r s25p s25g s25t s26a s26b paper repro"
[ ${#g[@]} -eq 0 ] && g=($ALL)
for n in "${g[@]}"; do   # in the order named on the command line
  if declare -F "grp_$n" >/dev/null; then "grp_$n"; pack_dirs; else echo "=== unknown group $n (valid: $ALL)" | tee -a "$OUT/summary.txt"; fi
done
pack_dirs
finish
exit 0
