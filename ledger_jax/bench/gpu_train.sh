#!/usr/bin/env bash
# Training on one GPU in one device call (at most ~9 minutes), from the repo root:
#   bash ledger_jax/bench/gpu_train.sh [bench_small] [bench_pi05] [bench_pi05_full] [train]
# (no names: all of them; 'train' runs only when TRAIN_DATA is set)
#   bench_small      python -m ledger_jax.bench train --config small --batch ${SMALL_BATCH:-256}
#   bench_pi05       ... --config pi05 --batch 32 --lora --remat (frozen Gemma weights in bf16: fits 80 GB)
#   bench_pi05_full  ... --config pi05 --batch 32 --no-lora --remat --no-ema (full fine-tune; may not fit)
#   train            python -m ledger_jax.train --config small on the dataset directory $TRAIN_DATA until the
#                    deadline (SIGTERM saves a checkpoint), resuming from the exported checkpoint in
#                    $TRAIN_FROM (default checkpoints/small, when it holds checkpoint.json); then the
#                    checkpoint is exported to $OUT/ckpt/ as files of at most 16 MB (bf16 parameters; the
#                    AdamW state only when everything fits in 96 MB, else AdamW resumes fresh). Bring
#                    $OUT/ckpt back as $TRAIN_FROM to continue in the next call.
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
if has train && [ -n "${TRAIN_DATA:-}" ]; then
  RUN=/tmp/train_small; FROM=${TRAIN_FROM:-checkpoints/small}; rm -rf "$RUN"; RESUME=""
  if [ -f "$FROM/checkpoint.json" ]; then
    python3 -m ledger_jax.train.export import "$RUN" "$FROM" 2>&1 | tail -1 | tee -a "$OUT/summary.txt" && RESUME="--resume"
  fi
  left=$(( DEADLINE - SECONDS - 75 ))   # leave time for the export
  echo "=== train_small: ${left}s on $TRAIN_DATA $RESUME" | tee -a "$OUT/summary.txt"
  if [ "$left" -gt 60 ]; then
    timeout --signal=TERM --kill-after=45 "$left" python3 -m ledger_jax.train --config small --data "$TRAIN_DATA" \
      --steps "${TRAIN_STEPS:-20000}" --out "$RUN" $RESUME --no-progress > "$OUT/train_small.log" 2>&1
    echo "rc=$? (130: stopped at the deadline with a checkpoint)" | tee -a "$OUT/summary.txt"
    [ -f "$RUN/metrics.jsonl" ] && cp "$RUN/metrics.jsonl" "$OUT/train_metrics.log" && tail -1 "$RUN/metrics.jsonl" | tee -a "$OUT/summary.txt"
    python3 -m ledger_jax.train.export export "$RUN" "$OUT/ckpt" 2>&1 | tail -1 | tee -a "$OUT/summary.txt"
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
