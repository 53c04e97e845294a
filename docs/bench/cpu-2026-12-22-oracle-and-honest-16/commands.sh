set -x
mkdir -p runs/honest16
cd "$(git rev-parse --show-toplevel)"

export PYTHONPATH=$PWD
RB=docs/bench/cpu-2026-12-13-closed-loop-planners/run_blocks.py
date
python $RB --config oracle --planner oracle --tasks all --blocks 0,4,26,38 --per-block 4 --task-major --out runs/honest16/oracle_all > runs/honest16/oracle_all.log 2>&1
date
for P in ledger tracker-only; do for Q in pixels oracle; do
python $RB --planner $P --perception $Q --on-defer hold --tasks Permanence,Reference --blocks 0,4,26,38 --per-block 4 --task-major --out runs/honest16/${P}_$Q > runs/honest16/${P}_$Q.log 2>&1
date
done; done
