#!/usr/bin/env bash
# The paper's four rows with one set of trained weights, on one GPU in one job, from the repo root:
#   bash ledger_jax/bench/gpu_rows.sh [none] [ledger] [tracker-only] [oracle]     (no names: all four, this order;
# the three pixel rows first: their XLA programs are the same, so the second and third load them from the compile
# cache: VideoUnmask on CPU compiles 39 s for ledger, then 16 s for tracker-only and 15 s for none)
# Weights: the training run /tmp/train_small when this machine kept it from the last job (gpu_train.sh),
# else the exported checkpoint in $ROWS_FROM (default checkpoints/small; python -m ledger_jax.train.export import).
# Each row: python -m ledger_jax.sweep --policy pi05 --checkpoint RUN --planner P --perception pixels (the
#   oracle row: --perception oracle, its subgoals come from the simulator) --on-defer hold --backend mjx --split test --seeds ${ROWS_SEEDS:-7} --tasks ${ROWS_TASKS:-all}
#   --episodes ${ROWS_EPISODES:-10} --batch ${ROWS_BATCH:-10} --workers ${ROWS_WORKERS:-16} ${ROWS_ARGS:-}
# (16 workers: every task of the first row compiles at once; with 8, each took 250-320 s to compile and the
# second 8 tasks could not start stepping within one job) into /tmp/rows/P, stopped (SIGTERM: finished episodes kept) when the job's deadline (DEADLINE) comes; a row cut
# short is continued by the next job with --resume when ROWS_RESUME=1 and the machine is the same.
# Results: $OUT/summary.txt (commands, walls, each row's table), $OUT/rows_P.tgz (the sweep folder without
# videos), $OUT/logs.tgz.
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
source ledger_jax/bench/gpu_common.sh
rows=("$@"); [ ${#rows[@]} -eq 0 ] && rows=(none ledger tracker-only oracle)
RUN=/tmp/train_small
if ! ls "$RUN"/checkpoints/[0-9]* >/dev/null 2>&1; then
  RUN=/tmp/rows_ckpt; rm -rf "$RUN"
  python3 -m ledger_jax.train.export import "$RUN" "${ROWS_FROM:-checkpoints/small}" 2>&1 | tail -1 | tee -a "$OUT/summary.txt"
fi
echo "weights: $RUN (latest step $(ls "$RUN"/checkpoints | sort -n | tail -1))" | tee -a "$OUT/summary.txt"
for P in "${rows[@]}"; do
  dir=/tmp/rows/$P; extra=""
  if [ -n "${ROWS_RESUME:-}" ] && [ -d "$dir" ]; then extra="--resume"; else rm -rf "$dir"; fi
  left=$(( DEADLINE - SECONDS ))
  if [ "$left" -lt 60 ]; then echo "=== row $P: skipped (deadline)" | tee -a "$OUT/summary.txt"; continue; fi
  echo "=== row $P: ${left}s" | tee -a "$OUT/summary.txt"
  t0=$(date +%s)
  timeout --signal=TERM --kill-after=30 "$left" python3 -m ledger_jax.sweep --policy pi05 --checkpoint "$RUN" \
    --planner "$P" --perception "$([ "$P" = oracle ] && echo oracle || echo pixels)" --on-defer hold --backend mjx --split test --seeds "${ROWS_SEEDS:-7}" \
    --tasks "${ROWS_TASKS:-all}" --episodes "${ROWS_EPISODES:-10}" --batch "${ROWS_BATCH:-10}" \
    --workers "${ROWS_WORKERS:-16}" --out "$dir" $extra ${ROWS_ARGS:-} --no-progress > "$OUT/row_$P.log" 2>&1
  echo "rc=$? wall=$(( $(date +%s) - t0 ))s" | tee -a "$OUT/summary.txt"
  [ -f "$dir/table.md" ] && cat "$dir/table.md" | tee -a "$OUT/summary.txt"
  [ -f "$dir/table.md" ] || tail -5 "$OUT/row_$P.log" | sed 's/^/    /' | tee -a "$OUT/summary.txt"
  tar czf "$OUT/rows_$P.tgz" -C /tmp/rows --exclude='*.mp4' "$P" 2>/dev/null || true
done
finish
exit 0
