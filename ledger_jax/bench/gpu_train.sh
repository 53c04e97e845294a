#!/usr/bin/env bash
# Training on one GPU in one job (at most ~9 minutes), from the repo root:
#   bash ledger_jax/bench/gpu_train.sh [bench_small] [bench_pi05] [bench_pi05_full] [record] [train]
# (no names: all of them; 'record' runs only when TRAIN_RECORD is set, 'train' only when TRAIN_DATA is set
# or 'record' made it)
#   bench_small      python -m ledger_jax.bench train --config small --batch ${SMALL_BATCH:-256}
#   bench_pi05       ... --config pi05 --batch 32 --lora --remat (frozen Gemma weights in bf16: fits 80 GB)
#   bench_pi05_full  ... --config pi05 --batch 32 --no-lora --remat --no-ema (full fine-tune; may not fit)
#   record           (with TRAIN_RECORD=TASKS) python -m ledger_jax.record of those tasks' train split (states,
#                    ${RECORD_EPISODES:-64} episodes a task, --backend ${RECORD_BACKEND:-mjx} --batch ${RECORD_BATCH:-64})
#                    with --workers ${RECORD_PROCS:-16} for at most ${RECORD_S:-240} s (then SIGINT), merged into /tmp/demos
#                    (python -m ledger_jax.data merge); the episodes committed by then stay readable and become
#                    TRAIN_DATA (a fresh machine keeps no dataset between jobs; RECORD_KEEP=1 reuses /tmp/demos
#                    when the machine is the last job's); RECORD_ARGS: more recorder flags (e.g. --res 64);
#                    RECORD_SEEDS (default 0); RECORD_PLATFORM=cpu runs the recorders' JAX on the host's cores
#                    (with RECORD_BACKEND=cpu: C MuJoCo); RECORD_CARRIED: carried states datasets merged in too
#   train            python -m ledger_jax.train --config ${TRAIN_CONFIG:-small} on the dataset directory $TRAIN_DATA until the
#                    deadline (SIGTERM saves a checkpoint), resuming from the exported checkpoint in
#                    $TRAIN_FROM (default checkpoints/small, when it holds checkpoint.json); then the
#                    checkpoint is exported to $OUT/ckpt/ as files of at most 16 MB (bf16 parameters; the
#                    AdamW state only when everything fits in 96 MB, else AdamW resumes fresh). Bring
#                    $OUT/ckpt back as $TRAIN_FROM to continue in the next job (a machine kept from the last
#                    job continues its own /tmp/train_small). TRAIN_ARGS: more trainer flags (e.g. --batch 128).
# Every figure: samples/s and MFU against the bf16 matmul rate measured in the same process.
# Results: $OUT/summary.txt (the commands, their JSON lines and a table last), $OUT/logs.tgz, $OUT/ckpt/.
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
source ledger_jax/bench/gpu_common.sh
names=("$@")
has() { [ ${#names[@]} -eq 0 ] && return 0; for n in "${names[@]}"; do [ "$n" = "$1" ] && return 0; done; return 1; }
B="python3 -m ledger_jax.bench train --json"
has bench_small && run bench_train_small 150 $B --config small --batch "${SMALL_BATCH:-256}"
has bench_pi05 && run bench_train_pi05 240 $B --config pi05 --batch 32 --lora --remat
has bench_pi05_full && run bench_train_pi05_full 200 $B --config pi05 --batch 32 --no-lora --remat --no-ema
if has record && [ -n "${TRAIN_RECORD:-}" ] && [ -f /tmp/demos/meta/info.json ] && [ -n "${RECORD_KEEP:-}" ]; then
  echo "=== record_demos: kept /tmp/demos from the last job on this machine" | tee -a "$OUT/summary.txt"
  python3 -m ledger_jax.data info /tmp/demos 2>&1 | head -1 | tee -a "$OUT/summary.txt"
  TRAIN_DATA=${TRAIN_DATA:-/tmp/demos}
elif has record && [ -n "${TRAIN_RECORD:-}" ]; then
  # python -m ledger_jax.record --workers ${RECORD_PROCS:-16}: recorder processes at once, each a share of the tasks
  # (their compiles run at once on the host's cores), merged; then merged again with any carried datasets
  rm -rf /tmp/demos /tmp/demos_new
  P=${RECORD_PROCS:-16}; lim=${RECORD_S:-240}
  echo "=== record_demos: $TRAIN_RECORD in $P processes, ${RECORD_EPISODES:-64} episodes a task, ${lim}s" | tee -a "$OUT/summary.txt"
  t0=$(date +%s)
  if [ "$P" -gt 0 ]; then
    ${RECORD_PLATFORM:+env JAX_PLATFORMS=$RECORD_PLATFORM} timeout --signal=INT --kill-after=60 "$lim" \
      python3 -m ledger_jax.record --tasks "$TRAIN_RECORD" --split train --seeds "${RECORD_SEEDS:-0}" \
      --episodes "${RECORD_EPISODES:-64}" --format states --backend "${RECORD_BACKEND:-mjx}" --batch "${RECORD_BATCH:-64}" \
      --workers "$P" --out /tmp/demos_new ${RECORD_ARGS:-} --no-progress > "$OUT/record_demos.log" 2>&1
    for f in /tmp/demos_new/.parts/part-*.log; do [ -f "$f" ] && cp "$f" "$OUT/record_$(basename "$f")"; done
  fi
  echo "wall=$(( $(date +%s) - t0 ))s" | tee -a "$OUT/summary.txt"
  have=(); for d in ${RECORD_CARRIED:-} /tmp/demos_new; do
    [ -f "$d/meta/info.json" ] && [ "$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['total_episodes'])" "$d/meta/info.json")" -gt 0 ] && have+=("$d")
  done
  python3 -m ledger_jax.data merge /tmp/demos "${have[@]}" 2>&1 | tail -2 | tee -a "$OUT/summary.txt"
  python3 -m ledger_jax.data info /tmp/demos 2>&1 | tee -a "$OUT/summary.txt"
  TRAIN_DATA=${TRAIN_DATA:-/tmp/demos}
fi
if has train && [ -n "${TRAIN_DATA:-}" ]; then
  RUN=/tmp/train_small; FROM=${TRAIN_FROM:-checkpoints/small}; RESUME=""
  if ls "$RUN"/checkpoints/[0-9]* >/dev/null 2>&1; then   # a machine kept from the last job: its run goes on
    RESUME="--resume"; echo "resuming $RUN (kept on this machine)" | tee -a "$OUT/summary.txt"
  elif [ -f "$FROM/checkpoint.json" ]; then
    rm -rf "$RUN"
    python3 -m ledger_jax.train.export import "$RUN" "$FROM" 2>&1 | tail -1 | tee -a "$OUT/summary.txt" && RESUME="--resume"
  else
    rm -rf "$RUN"
  fi
  left=$(( DEADLINE - SECONDS - 75 ))   # leave time for the export
  echo "=== train_${TRAIN_CONFIG:-small}: ${left}s on $TRAIN_DATA $RESUME" | tee -a "$OUT/summary.txt"
  if [ "$left" -gt 60 ]; then
    timeout --signal=TERM --kill-after=45 "$left" python3 -m ledger_jax.train --config "${TRAIN_CONFIG:-small}" --data "$TRAIN_DATA" \
      --steps "${TRAIN_STEPS:-20000}" --out "$RUN" $RESUME ${TRAIN_ARGS:-} --no-progress > "$OUT/train_small.log" 2>&1
    echo "rc=$? (130: stopped at the deadline with a checkpoint)" | tee -a "$OUT/summary.txt"
    [ -f "$RUN/metrics.jsonl" ] && cp "$RUN/metrics.jsonl" "$OUT/train_metrics.log" && tail -1 "$RUN/metrics.jsonl" | tee -a "$OUT/summary.txt"
    if ls "$RUN"/checkpoints/[0-9]* >/dev/null 2>&1; then
      python3 -m ledger_jax.train.export export "$RUN" "$OUT/ckpt" 2>&1 | tail -1 | tee -a "$OUT/summary.txt"
    else
      echo "no checkpoint to export (see train_small.log)" | tee -a "$OUT/summary.txt"
    fi
  fi
fi
python3 - "$OUT/summary.txt" <<'EOF' | tee -a "$OUT/summary.txt"
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith('{"bench": "train"')]
print(f"{'config':8} {'batch':>5} {'lora':>5} {'remat':>5} {'ema':>4} {'samples/s':>10} {'step ms':>9} "
      f"{'TFLOP/s':>8} {'matmul':>7} {'MFU':>6} {'mem GB':>7}")
for r in rows:
    print(f"{r['config']:8} {r['batch']:5d} {str(r['lora']):>5} {str(r['remat']):>5} {str(r['ema']):>4} "
          f"{r['samples_per_s']:10.1f} {r['step_ms']:9.1f} {r['achieved_tflops']:8.1f} {r['matmul_peak_tflops']:7.1f} "
          f"{100 * r['mfu']:5.1f}% {r.get('peak_memory_gb', float('nan')):7.1f}")
EOF
finish
exit 0
