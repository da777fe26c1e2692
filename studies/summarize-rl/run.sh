#!/usr/bin/env bash
# The summarisation RL comparison of tasks/summarize/README.md (issue 16): SciTLDR-A, one
# MLE start per seed (12 epochs = 1,500 steps at 2e-3, bigrams blocked), then 200 more
# steps of each of 7 learners at 5e-4, 5 seeds, the whole test split (618). About 2 h on
# two cores (2 runs at a time, one thread each). Rerunning skips finished runs.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-runs/sum-compare}
OMP_NUM_THREADS=1 python benchmarks/quality.py --task summarize --data ../shared/data/scitldr_a \
  --init bc --init-args "--num-train-epochs 12 --learning-rate 0.002" \
  --algos bc,mixed,scst,gnmt_mixed,bc_rl,dagger,aggrevate \
  --variants 'dagger=dagger:--rollin-examples 800;aggrevate=aggrevate:--rollin-examples 800' \
  --max-steps 200 --learning-rate 0.0005 --seeds 0,1,2,3,4 --test-size 618 --jobs 2 \
  --task-options '{"no_repeat_ngram_size": 2}' --out "$OUT" "$@"
# What the exact ROUGE-L expert says at each learner's own states (test outputs), and at
# the MLE start's dev outputs (seed 0's start was decoded on validation).
OMP_NUM_THREADS=1 python tasks/summarize/oracle_probe.py "$OUT"/{bc,mixed,dagger,aggrevate}-seed0 \
  --json studies/summarize-rl/oracle-probe-test.json > studies/summarize-rl/oracle-probe-test.md
OMP_NUM_THREADS=1 python tasks/summarize/oracle_probe.py "$OUT"/init-bc-seed0 \
  --json studies/summarize-rl/oracle-probe-dev.json > studies/summarize-rl/oracle-probe-dev.md
# Per-cell scores for readers (no weights).
mkdir -p studies/summarize-rl/cells
for run in "$OUT"/*-seed*; do cp "$run/metrics.json" "studies/summarize-rl/cells/$(basename "$run").json"; done
cp "$OUT/report.md" studies/summarize-rl/report.md
