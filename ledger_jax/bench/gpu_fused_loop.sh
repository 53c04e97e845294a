#!/usr/bin/env bash
# The closed loop with the fused renderer against the XLA one, on one GPU (MJX physics), run from the
# repo root:   OUT=gpu_out bash ledger_jax/bench/gpu_fused_loop.sh
# What it checks before envs/render/renderer.py's GPU_IMPL may become "fused":
#  1. frames: `bench render --impl both` on the two task scenes (pixels of both renderers, same worlds);
#  2. the closed loop: the same sweep twice, renderer "xla" then "fused" (GPU_IMPL set in the process),
#     with --deterministic (so only the renderer differs) and the pi05 policy on random small weights,
#     whose actions read every rendered front and wrist frame (the scripted policy renders nothing), a
#     short episode limit; then `bench compare` of the per-episode records (status, steps, every
#     decision's prompt hash, plan and subgoal, completed steps).
# Writes summary.txt, gpu.txt, compare.txt / .json, episodes_{xla,fused}.jsonl and logs.tgz under $OUT;
# prints the comparison table last.
# LOOP_TASKS, LOOP_EPISODES, LOOP_LIMIT (rollout steps per episode) change the loop's size.
set -u
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
source ledger_jax/bench/gpu_common.sh
TASKS=${LOOP_TASKS:-VideoUnmask,ButtonUnmask}
EPISODES=${LOOP_EPISODES:-4}
LIMIT=${LOOP_LIMIT:-96}
run frames 120 python3 -m ledger_jax.bench render --backend mjx --impl both --scene "$TASKS" --worlds 256 \
  --res 256 --json
LOOP='import sys; import envs.render.renderer as R; R.GPU_IMPL = sys.argv[1]; from envs.tasks import base as TB
TB.EPISODE_LIMIT = int(sys.argv[2]); from ledger_jax import sweep; sys.exit(sweep.main(sys.argv[3:]))'
for impl in xla fused; do
  run "loop_$impl" 200 python3 -c "$LOOP" "$impl" "$LIMIT" --tasks "$TASKS" --episodes "$EPISODES" \
    --batch "$EPISODES" --policy pi05 --checkpoint random:small --backend mjx --deterministic \
    --out "$OUT/loop_$impl" --no-progress
done
python3 -m ledger_jax.bench compare "$OUT/loop_xla" "$OUT/loop_fused" --json > "$OUT/compare.txt" 2>&1
tail -1 "$OUT/compare.txt" > "$OUT/compare.json"
for impl in xla fused; do   # keep the episodes, not the whole output folders (the tool returns 8 files)
  [ -f "$OUT/loop_$impl/episodes.jsonl" ] && mv "$OUT/loop_$impl/episodes.jsonl" "$OUT/episodes_$impl.jsonl"
  rm -rf "$OUT/loop_$impl"
done
finish
echo "=== per-episode records, renderer xla (A) vs fused (B), $TASKS, $EPISODES episodes, limit $LIMIT:"
head -n -1 "$OUT/compare.txt"
exit 0
