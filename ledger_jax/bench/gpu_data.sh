#!/usr/bin/env bash
# Dataset throughput on one GPU (run from the repo root on the device machine, one call, < 9.5 min):
#   bash ledger_jax/bench/gpu_data.sh [pickx] [vunmask] [rerender] [lerobot]   (no names: all four)
# 1. records the states format of PickXtimes and VideoUnmask on MJX at batch 2048 / 1024 (frames =
#    control steps written per second, compile timed apart), keeping the VideoUnmask dataset;
# 2. times the device re-render of training batches from it: 64 x (2 cameras + 32 memory frames);
# 3. records 32 VideoUnmask episodes in the LeRobot layout at 256 px (re-render + mp4v on this host).
# Logs and JSON lines go to $OUT (or ./gpu_out); a table is printed last.
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
source ledger_jax/bench/gpu_common.sh
names=("$@")
has() { [ ${#names[@]} -eq 0 ] && return 0; for n in "${names[@]}"; do [ "$n" = "$1" ] && return 0; done; return 1; }
DS=/tmp/ds_videounmask
rm -rf "$DS"
has pickx && run record_states_pickx 200 python3 -m ledger_jax.bench record --task PickXtimes --backend mjx --batch 2048 --format states --json
has vunmask && run record_states_vunmask 150 python3 -m ledger_jax.bench record --task VideoUnmask --backend mjx --batch 1024 --format states --out "$DS" --json
has rerender && run data_rerender 80 python3 -m ledger_jax.bench data --dataset "$DS" --batch 64 --memory 32 --json
has lerobot && run record_lerobot_vunmask 110 python3 -m ledger_jax.bench record --task VideoUnmask --backend mjx --batch 32 --format lerobot --seed 5 --mp4 --json
python3 - "$OUT/summary.txt" <<'PY' | tee "$OUT/table.md"
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
print("| what | device | batch | frames | wall s | frames/s | bytes/frame |")
print("|---|---|---:|---:|---:|---:|---|")
for r in rows:
    if "format" in r:
        b = ", ".join(f"{k.split('_')[0]} {v}" for k, v in r.items() if k.endswith("bytes_per_frame"))
        b += f"; mp4v alone {r['mp4_frames_per_s']} frames/s" if "mp4_frames_per_s" in r else ""
        print(f"| record {r['task']} {r['format']} {r['res']}px | {r['device']} | {r['batch']} | {r['frames']} | "
              f"{r['wall_s']} | {r['frames_per_s']} | {b} |")
    else:
        print(f"| re-render {r['batch']} x (2 + {r['memory']}) at {r['res']}px | {r['device']} | {r['batch']} | "
              f"{r['frames_per_batch']} | {r['batch_ms'] / 1e3:.4f} | {r['frames_per_s']} | device {r['device_bytes']} B |")
PY
finish
exit 0
