#!/usr/bin/env bash
# Exploration groups for a GPU machine, each named by what it measures, run in the order named:
#   OUT=DIR DEADLINE=S bash ledger_jax/bench/gpu_explore.sh GROUP...     (no GROUP: every group)
# Baselines run first in each group, in the same process or the same call, so ratios are within a run.
# Each group fits a call of about 9 minutes unless noted; BENCHMARKS.md names the group behind a figure.
#   physics-implicit     MJX step, 8,192 worlds, contact cap 64: the implicit solve per tree block against the
#                        full nv x nv one (--implicit full, the baseline), Newton 2 / 4 and CG 4 / 8 with pair
#                        budget 8 (~7 min)
#   physics-levers       cap 64 with Newton 2 / 4 (the baseline), its profile, pair budget 8, CG 4 / 8, cap 56,
#                        dense Jacobian, elliptic cone
#   physics-cg           Newton 2 / 4 (the baseline), CG 4 / 8, CG 2 / 4, CG 4 / 8 with pair budget 8, then the
#                        physics bench's GPU-marked test (~7 min)
#   physics-latency      the step at the closed loop's batch (150 worlds): XLA command buffers, 2 / 4 iterations,
#                        dense Jacobian (LAT_ALL=1: command buffers with 2 / 4 too)
#   physics-mps          4 processes of the 150-world step at once, time-sliced, then under CUDA MPS
#   render-fused-vs-xla  the fused Pallas kernel against the XLA batch path in one process (--impl both: both
#                        timed, their pictures compared), 2048 worlds, tile 16, every task scene's front camera
#                        (~40 s a scene: 8 scenes fit a call; TASKS_RENDER=A,B,... names them, `library` too)
#   render-profile       one scene (RENDER_SCENE, default VideoUnmask) profiled on both paths (~4 min)
#   render-fused-tiles   the fused kernel at tiles 8 and 32, with 8 warps, and a profile at tile 16
#   policy-fused-b128    pi0.5: the fused denoising loop against the reference loop at batch 1 and 128, then
#                        the split-weight / split-attention variants at batch 1 with a profile
#   tasks-compile        compile the object-memory tasks' programs at once into the cache (OBJ_TASKS="A B")
#   tasks-episodes       then each task's 50 oracle episodes on MJX, one task at a time on an idle card
#   loop-batch           one task (PickXtimes) at large batches: BATCHES (default 4096 8192), WAVES episodes
#                        per slot (default 2: the second wave refills freed slots), each stopped after BATCH_S s
#   paper-protocol       the paper protocol (2,400 episodes), --workers sharing the card until the deadline;
#                        PAPER_WORKERS (8), PAPER_XLA (XLA_FLAGS), PAPER_ARGS (more flags), PAPER_MPS=1 (the
#                        script's own MPS daemon instead of the sweep's --mps auto)
#   loop-repro           the same episodes four times at once under MPS, two plain and two with deterministic
#                        XLA ops, then per-episode differences (bench compare); REPRO_TASKS, REPRO_EPISODES,
#                        REPRO_SEEDS, REPRO_S
#   gpu-tests            the GPU-marked tests
# Same set-up as gpu_suite.sh (gpu_common.sh: carried wheels, logs and JSON lines under $OUT).
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
source ledger_jax/bench/gpu_common.sh
g=("$@")   # groups to run, in this order (none: every group)
pack_dirs() {  # sweep output folders -> one .tgz each (at most 8 files come back from a call); after each group
  for d in "$OUT"/batch_* "$OUT"/paper_run "$OUT"/repro_[pd]*_[ab]; do
    [ -d "$d" ] && (cd "$OUT" && tar czf "$(basename "$d").tgz" "$(basename "$d")" && rm -rf "$d")
  done
}
Q="python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 1 --max-contact-points 64 --json"
grp_physics_implicit() {
  run newton_full 100 $Q --iterations 2 --ls-iterations 4 --implicit full
  run newton_blocks 100 $Q --iterations 2 --ls-iterations 4
  run cg_gp8_full 100 $Q --solver cg --iterations 4 --ls-iterations 8 --max-geom-pairs 8 --implicit full
  run cg_gp8_blocks 100 $Q --solver cg --iterations 4 --ls-iterations 8 --max-geom-pairs 8
}
grp_physics_levers() {
  run cap64_i2 90 $Q --iterations 2 --ls-iterations 4
  run cap64_i2_prof 120 $Q --iterations 2 --ls-iterations 4 --profile /tmp/prof_levers
  run cap64_i2_gp8 90 $Q --iterations 2 --ls-iterations 4 --max-geom-pairs 8
  run cap64_cg 90 $Q --solver cg --iterations 4 --ls-iterations 8
  run cap56_i2 90 python3 -m ledger_jax.bench physics --backend mjx --worlds 8192 --steps 10 --repeats 1 \
    --max-contact-points 56 --iterations 2 --ls-iterations 4 --json
  run cap64_i2_dense 90 $Q --iterations 2 --ls-iterations 4 --jacobian dense
  run cap64_i2_elliptic 90 $Q --iterations 2 --ls-iterations 4 --cone elliptic   # 3 rows a contact, not 4
}
grp_physics_cg() {
  run newton_i2 120 $Q --iterations 2 --ls-iterations 4
  run cg 120 $Q --solver cg --iterations 4 --ls-iterations 8
  run cg_i2 120 $Q --solver cg --iterations 2 --ls-iterations 4
  run cg_gp8 120 $Q --solver cg --iterations 4 --ls-iterations 8 --max-geom-pairs 8
  run physics_gpu_test 120 python3 -m pytest -q -m gpu tests/test_bench_tools.py -k physics -p no:cacheprovider
}
GRAPHS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
L="python3 -m ledger_jax.bench physics --backend mjx --worlds 150 --steps 100 --repeats 2 --json"
grp_physics_latency() {
  run lat_base 120 $L
  XLA_FLAGS="$GRAPHS" run lat_graphs 120 $L
  run lat_i2 120 $L --iterations 2 --ls-iterations 4
  run lat_dense 120 $L --jacobian dense
  [ -n "${LAT_ALL:-}" ] && XLA_FLAGS="$GRAPHS" run lat_graphs_i2 120 $L --iterations 2 --ls-iterations 4
  return 0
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
grp_physics_mps() {
  L4="python3 -m ledger_jax.bench physics --backend mjx --worlds 150 --steps 150 --repeats 1 --json"
  conc conc4_plain 4 $L4
  if mps_on; then conc conc4_mps 4 $L4; mps_off; fi
}
R="python3 -m ledger_jax.bench render --backend mjx --res 256 --json --worlds 2048 --iters 3 --tile 16"
grp_render_fused_vs_xla() {  # a JSON line per scene in the log as each finishes
  local T=${TASKS_RENDER:-$(python3 -c "from envs import TASKS; print(','.join(TASKS))")}
  run render_fused_vs_xla 540 $R --impl both --scene "$T"
}
grp_render_profile() {
  local S=${RENDER_SCENE:-VideoUnmask}
  run render_fused_prof 120 $R --path batch --scene "$S" --impl fused --profile /tmp/prof_render_fused
  run render_xla_prof 120 $R --path batch --scene "$S" --profile /tmp/prof_render_xla
}
grp_render_fused_tiles() {
  local F="python3 -m ledger_jax.bench render --backend mjx --res 256 --json --worlds 2048 --iters 3 --path batch --impl fused"
  run fused_t8 100 $F --tile 8
  run fused_t32_w8 100 $F --tile 32 --num-warps 8
  run fused_t16_w8 100 $F --tile 16 --num-warps 8
  run fused_t16_prof 100 $F --tile 16 --profile /tmp/prof_fused_t16
}
grp_policy_fused_b128() {
  run policy_fused_b128 300 python3 -m ledger_jax.bench policy --config pi05 --batch 1,128 \
    --variants "base;fused+unroll" --json
  # the memcpys left in the fused loop: per-step weight slices, prefix-KV concatenation
  run policy_split_b1 240 python3 -m ledger_jax.bench policy --config pi05 --batch 1 \
    --variants "fused+unroll;fused+split;fused+split+sattn;fused+unroll+sattn" --profile /tmp/prof_split --json
}
OBJ=${OBJ_TASKS:-"VideoUnmask ButtonUnmask VideoUnmaskSwap ButtonUnmaskSwap PickHighlight VideoRepick VideoPlaceButton VideoPlaceOrder"}
grp_tasks_compile() {  # on the host's cores, 8 at once
  echo "=== tasks-compile: compile-only x $(echo $OBJ | wc -w)" | tee -a "$OUT/summary.txt"
  local t0=$(date +%s)
  for t in $OBJ; do timeout 300 python3 -m ledger_jax.bench episodes --backend mjx --episodes 50 --compile-only \
      --tasks "$t" > "$OUT/warm_$t.log" 2>&1 & done; wait
  echo "wall=$(( $(date +%s) - t0 ))s" | tee -a "$OUT/summary.txt"
  grep -h '^\[row' "$OUT"/warm_*.log | tee -a "$OUT/summary.txt"
}
grp_tasks_episodes() {  # ~2-3 min a task with what compile remains; a '[row] {json}' line per task
  for t in $OBJ; do run "ep_$t" 200 python3 -m ledger_jax.bench episodes --backend mjx --episodes 50 --json --tasks "$t"; done
}
grp_loop_batch() {  # results.json's metadata.timing: peak device bytes, device vs host seconds, slot steps/s
  # (SIGTERM at BATCH_S: the sweep stops at a chunk boundary and keeps its files)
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
grp_paper_protocol() {  # the sweep starts CUDA MPS itself (--mps auto); PAPER_MPS=1: the script's daemon
  # instead (the sweep then records mps "external")
  local on=0
  [ -n "${PAPER_MPS:-}" ] && mps_on && on=1
  XLA_FLAGS="${PAPER_XLA:-}" run paper_run 600 python3 -m ledger_jax.sweep --config paper --backend mjx \
    --workers "${PAPER_WORKERS:-8}" --no-progress --out "$OUT/paper_run" ${PAPER_ARGS:-}
  [ $on = 1 ] && mps_off
  grep -h "episodes in\|this run" "$OUT/paper_run.log" | tail -3 | tee -a "$OUT/summary.txt"
}
grp_loop_repro() {
  local T=${REPRO_TASKS:-InsertPeg} on=0 t0
  mps_on && on=1
  RS="python3 -m ledger_jax.sweep --tasks $T --episodes ${REPRO_EPISODES:-50} --seeds ${REPRO_SEEDS:-7,42,0} --backend mjx --mps off --no-progress"
  echo "=== loop-repro: 4 x $RS (2 plain, 2 with --xla_gpu_deterministic_ops=true)" | tee -a "$OUT/summary.txt"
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
grp_gpu_tests() {
  run gpu_tests 300 python3 -m pytest -q -m gpu tests -p no:cacheprovider -rA
}
ALL="physics-implicit physics-levers physics-cg physics-latency physics-mps render-fused-vs-xla render-profile render-fused-tiles policy-fused-b128 tasks-compile tasks-episodes loop-batch paper-protocol loop-repro gpu-tests"
[ ${#g[@]} -eq 0 ] && g=($ALL)
for n in "${g[@]}"; do   # in the order named on the command line
  f="grp_${n//-/_}"
  if [[ " $ALL " == *" $n "* ]] && declare -F "$f" >/dev/null; then "$f"; pack_dirs
  else echo "=== unknown group $n (valid: $ALL)" | tee -a "$OUT/summary.txt"; fi
done
pack_dirs
finish
exit 0
