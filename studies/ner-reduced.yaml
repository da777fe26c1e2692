# A scaled-down copy of studies/talk.yaml that fits two CPU cores in about half an hour:
# the twelve learners on named-entity tagging only (WikiANN English, the task where BC is
# known to learn with a real exposure gap — tasks/ner/README.md), 3 seeds, the first 8,000
# training sentences, 150 equal gradient steps of 16 sources, the first 1,000 test
# sentences; the reward-learning learners draw k = 2 samples per source (the smallest
# leave-one-out baseline) and DRIL's ensemble is 3 members of half an epoch each.
# Reductions against the talk's grid: 1 task of 3, 3 seeds of 5, 8,000 of 20,000
# sentences, 150 of 1,250 steps, k = 2 of 4, 3 members of 5. A 500-step attempt measured
# about 7 minutes per RL cell on one core: 24 RL cells did not fit this session.
#
#   seqil study --config studies/ner-reduced.yaml
name: ner-reduced
output_dir: runs/study-ner-reduced
seeds: 3
jobs: 2
threads: 1
test_split: test
max_test_examples: 1000
bootstrap_reps: 10000
improvement_reps: 2000
profile_reps: 2000
anchor_seeds: 3
learnt_margin: 0.05
options:
  max_eval_examples: 300
  max_train_examples: 8000
  per_device_train_batch_size: 16
tasks:
  ner:
    data: ../shared/data/wikiann_en
    metric: span_f1
    options: {max_steps: 150, learning_rate: 0.003}
learners:
  - bc
  - {name: knn, init: bc}
  - {name: lwl, init: bc}
  # The reward learners start from the same seed's BC cell, as in the talk (studies/talk.yaml).
  - {name: cr, init: bc, options: {samples_per_source: 2}}
  - {name: bc_cr, init: bc, options: {samples_per_source: 2}}
  - {name: gail, init: bc, options: {samples_per_source: 2}}
  - {name: bc_gail, init: bc, options: {samples_per_source: 2}}
  - {name: airl, init: bc, options: {samples_per_source: 2}}
  - {name: bc_airl, init: bc, options: {samples_per_source: 2}}
  - {name: red, init: bc, options: {samples_per_source: 2}}
  - {name: bc_red, init: bc, options: {samples_per_source: 2}}
  - {name: dril, init: bc, options: {samples_per_source: 2, ensemble_size: 3, ensemble_epochs: 0.5}}
