#!/usr/bin/env bash
# The span-oracle study of tasks/ner/README.md (issue 16): WikiANN English, first 5,000
# training sentences, 2 epochs (314 steps) at the study's learning rate 3e-3, first 1,000
# test sentences, 5 seeds, 11 rows. About 100 min on two cores (2 runs at a time, one
# thread each). Rerunning skips finished runs; a killed run resumes (--resume).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-runs/ner-span-study}
SPAN='--task-options "{\"oracle\": \"span\"}"'
IOB='--task-options "{\"iob2_constraints\": true}"'
SPAN_IOB='--task-options "{\"oracle\": \"span\", \"iob2_constraints\": true}"'
VARIANTS="dagger_span=dagger:$SPAN;aggrevate_span=aggrevate:$SPAN;bc_iob2=bc:$IOB"
VARIANTS+=";dagger_span_iob2=dagger:$SPAN_IOB;aggrevate_span_iob2=aggrevate:$SPAN_IOB"
VARIANTS+=";bc_e3=bc:--num-train-epochs 3;dagger_k1=dagger:--rounds 2 --round-epochs 1"
VARIANTS+=";dagger_span_k1=dagger:--rounds 2 --round-epochs 1 $SPAN"
OMP_NUM_THREADS=1 python benchmarks/quality.py --task ner --data ../shared/data/wikiann_en \
  --seeds 0,1,2,3,4 --jobs 2 --num-train-epochs 2 --learning-rate 0.003 --test-size 1000 \
  --max-train-examples 5000 \
  --algos bc,dagger,aggrevate,dagger_span,aggrevate_span,bc_iob2,dagger_span_iob2,aggrevate_span_iob2,bc_e3,dagger_k1,dagger_span_k1 \
  --variants "$VARIANTS" \
  --against bc_e3=bc,dagger_k1=bc_e3,dagger_span_k1=bc_e3,dagger_span_iob2=bc_iob2,aggrevate_span_iob2=bc_iob2 \
  --out "$OUT" "$@"
# Every run's TF / FR errors judged by both oracles (test), and the mechanism on dev.
OMP_NUM_THREADS=1 python tasks/ner/oracle_analysis.py errors "$OUT"/*-seed* \
  --max-examples 1000 --json studies/ner-span/errors-test.json > studies/ner-span/errors-test.md
OMP_NUM_THREADS=1 python tasks/ner/oracle_analysis.py mechanism \
  "$OUT"/{bc,dagger,aggrevate,dagger_span}-seed0 --split validation --max-examples 1000 \
  --json studies/ner-span/mechanism-dev.json > studies/ner-span/mechanism-dev.md
# Per-cell scores for readers (no weights).
mkdir -p studies/ner-span/cells
for run in "$OUT"/*-seed*; do cp "$run/metrics.json" "studies/ner-span/cells/$(basename "$run").json"; done
cp "$OUT/report.md" studies/ner-span/report.md
