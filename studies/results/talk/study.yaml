# The seed talk's grid on seqil's three tasks (Brantley, "An Empirical Study of Imitation
# Learning"; issues 12 and 18): twelve learners on the same seq2seq policy (the default tiny
# T5), every learner but BC started from the same seed's BC cell as in the talk, 5 seeds,
# scored on the test split and reported as the talk does (mean, median, IQM, optimality gap
# with stratified-bootstrap intervals; performance profiles; P(bc_X > X)) on normalised
# scores. Results: studies/results/talk/ (report, figures, every cell's records).
#
#   seqil study --config studies/talk.yaml --dry-run     # the 195 cells and their commands
#   seqil study --config studies/talk.yaml               # run (resumable), then report
#   seqil study --config studies/talk.yaml --report-only # rebuild runs/study-talk/report.md
#
# Sized to finish in one sitting of about 2 h on two CPU cores (jobs 2, one thread a cell).
# Every reduction from the task READMEs' study settings, stated (studies/results/talk/README.md
# gives the reasons and the measured cell costs):
# - The BC row (and init) trains S steps, each other learner P more steps from it (knn / lwl
#   none: a vote on BC's frozen features); S and P per task below. Nothing else is equal-step,
#   so the grid adds `bc_continued`: BC itself for the same P more steps from the same init,
#   the equal-steps control of every "X beats BC" reading (bc_cr is the other control).
#   - ner (WikiANN-en): the first 8,000 training sentences, batch 16, S = 300, P = 100
#     (README setting: all 20k, 1,250 steps);
#   - descramble (polarity + OpenNMT, first 8 tokens): all 17.6k sentences, batch 32,
#     S = 1,500, P = 100 (README setting: 3,857 steps);
#   - summarize (SciTLDR-A, trigram blocking): batch 16, S = 600, P = 20 (README: 1,500):
#     a summarisation RL step costs ~1.5 s (k = 2 samples of up to 64 tokens), so 20 more
#     steps per row is what fits the two hours; it measures what a short fine-tune does.
# - Reward learners draw k = 2 samples per source (recipes: 4); RED pre-fits its predictor
#   for at most 5 epochs (default 30, stopped early on a held-out plateau either way).
# - DRIL's ensemble: 3 members (recipes: 5), each the BC init fine-tuned for a quarter epoch
#   on its bootstrap resample (recipes: 10 epochs; the copy init is DRIL's rule under --model).
# - The end-of-run dev decode reads 100 examples (50 on summarisation); the test split's
#   first 1,000 examples are scored (all 618 of SciTLDR-A).
# - One learning rate per task for every row (BC's), the recipes' own rates (5e-4 for the
#   RL learners) are not used: the grid fixes the rate as it fixes the steps.
name: talk
output_dir: runs/study-talk
seeds: 5                      # 0..4
jobs: 2                       # cells at a time (one CPU thread each)
threads: 1
test_split: test
max_test_examples: 1000
bootstrap_reps: 10000
improvement_reps: 2000
profile_reps: 2000
anchor_seeds: 3
learnt_margin: 0.05
options:                      # every cell's `seqil train` options
  max_eval_examples: 100      # the end-of-run dev decode (not used by the report)
tasks:
  ner:
    data: ../shared/data/wikiann_en
    metric: span_f1
    options: {max_steps: 100, learning_rate: 0.003, max_train_examples: 8000,
              per_device_train_batch_size: 16}
    learner_options:
      bc: {max_steps: 300}
  descramble:
    data: ../shared/data/sentence_polarity,../shared/data/opennmt_en
    metric: token_kendall_tau
    task_options: {dev_size: 1000, test_size: 2000, max_source_length: 9, max_target_length: 9}
    options: {max_steps: 100, learning_rate: 0.003, per_device_train_batch_size: 32}
    learner_options:
      bc: {max_steps: 1500}
  summarize:
    data: ../shared/data/scitldr_a
    metric: rougeL
    task_options: {no_repeat_ngram_size: 3}
    options: {max_steps: 20, learning_rate: 0.002, per_device_train_batch_size: 16,
              max_eval_examples: 50}
    learner_options:
      bc: {max_steps: 600}
learners:
  - bc
  # Every other learner starts from the same seed's BC cell, as in the talk (its DRIL slide
  # lists "a policy trained by behaviour cloning" among the inputs, and the DRIL authors'
  # code loads BC weights first): the lazy learners read their (state feature, expert
  # action) pairs from that frozen policy, the reward learners' features and policy start
  # there. The cell's steps column counts the init's steps (init_steps) too.
  - {name: bc_continued, algo: bc, init: bc}
  - {name: knn, init: bc}
  - {name: lwl, init: bc}
  - {name: cr, init: bc, options: {samples_per_source: 2}}
  - {name: bc_cr, init: bc, options: {samples_per_source: 2}}
  - {name: gail, init: bc, options: {samples_per_source: 2}}
  - {name: bc_gail, init: bc, options: {samples_per_source: 2}}
  - {name: airl, init: bc, options: {samples_per_source: 2}}
  - {name: bc_airl, init: bc, options: {samples_per_source: 2}}
  - {name: red, init: bc, options: {samples_per_source: 2, red_prefit_epochs: 5}}
  - {name: bc_red, init: bc, options: {samples_per_source: 2, red_prefit_epochs: 5}}
  - {name: dril, init: bc, options: {samples_per_source: 2, ensemble_size: 3,
                                   ensemble_epochs: 0.25}}
