# The seed talk's grid on seqil's three tasks (Brantley, "An Empirical Study of Imitation
# Learning"; issue 12): twelve learners on the same seq2seq policy (the default tiny T5,
# from scratch), 5 seeds, equal gradient steps per task, scored on the test split and
# reported as the talk does (mean, median, IQM, optimality gap with stratified-bootstrap
# intervals; performance profiles; P(bc-X > X)) on normalised scores.
#
#   seqil study --config studies/talk.yaml --dry-run     # the 180 cells and their commands
#   seqil study --config studies/talk.yaml               # run (resumable), then report
#   seqil study --config studies/talk.yaml --report-only # rebuild runs/study-talk/report.md
#
# Task settings are the task READMEs' study settings (tasks/<task>/README.md): WikiANN at
# BC's 2-epoch budget (1,250 steps, learning rate 3e-3); descrambling on sentence polarity +
# OpenNMT English, first 8 tokens, 7 epochs' steps (3,857, 3e-3); SciTLDR-A with trigram
# blocking at the MLE stage's budget (1,500 steps, 2e-3). Each learner's own settings are its
# recipe tasks/<task>/configs/<algo>.yaml. The study options below override the recipes'
# step budgets and learning rates so every row of a task trains for the same steps.
# At these sizes the grid is days of CPU time on two cores: to scale it down, copy this file
# and lower `seeds` (never below 3), `max_steps` or `max_train_examples` — and say so.
name: talk
output_dir: runs/study-talk
seeds: 5                      # 0..4
jobs: 2                       # cells at a time (one CPU thread each)
threads: 1
test_split: test
max_test_examples: 2000       # the first 2,000 test examples (all 618 of SciTLDR-A)
bootstrap_reps: 10000
improvement_reps: 2000
profile_reps: 2000
anchor_seeds: 3
learnt_margin: 0.05
options:                      # every cell's `seqil train` options
  max_eval_examples: 1000     # the end-of-run dev decode
tasks:
  ner:
    data: ../shared/data/wikiann_en
    metric: span_f1
    options: {max_steps: 1250, learning_rate: 0.003}
  descramble:
    data: ../shared/data/sentence_polarity,../shared/data/opennmt_en
    metric: token_kendall_tau
    task_options: {dev_size: 1000, test_size: 2000, max_source_length: 9, max_target_length: 9}
    options: {max_steps: 3857, learning_rate: 0.003}
  summarize:
    data: ../shared/data/scitldr_a
    metric: rougeL
    task_options: {no_repeat_ngram_size: 3}
    options: {max_steps: 1500, learning_rate: 0.002}
learners:
  - bc
  # Every other learner starts from the same seed's BC cell, as in the talk (its DRIL slide
  # lists "a policy trained by behaviour cloning" among the inputs, and the DRIL authors'
  # code loads BC weights first): the lazy learners read their (state feature, expert
  # action) pairs from that frozen policy, the reward learners' features and policy start
  # there. The cell's steps column counts the init's steps (init_steps) too.
  - {name: knn, init: bc}
  - {name: lwl, init: bc}
  - {name: cr, init: bc}
  - {name: bc_cr, init: bc}
  - {name: gail, init: bc}
  - {name: bc_gail, init: bc}
  - {name: airl, init: bc}
  - {name: bc_airl, init: bc}
  - {name: red, init: bc}
  - {name: bc_red, init: bc}
  - {name: dril, init: bc}
