# A tiny study for tests and CI: the embedded descrambling data, two learners, two seeds, a
# handful of steps. It checks that the harness runs end to end (cells, resume, anchors,
# report, figures); its numbers mean nothing.
#   seqil study --config studies/tiny.yaml            # -> runs/study-tiny/report.md
name: tiny
output_dir: runs/study-tiny
seeds: [0, 1]
jobs: 2
threads: 1
test_split: test
max_test_examples: 16
bootstrap_reps: 200
profile_reps: 100
anchor_seeds: 2
rank_unlearnt: true # 4 steps learn nothing: rank anyway, to exercise the report and figures
options:            # every cell's `seqil train` options (equal steps)
  max_steps: 4
  max_train_examples: 64
  max_eval_examples: 8
  per_device_train_batch_size: 16
tasks:
  descramble: {}    # embedded default data; headline metric token_kendall_tau
learners:
  - bc
  - dagger
