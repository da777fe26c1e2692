# Lifelong IRL in the sampled form (issue 21 §2, "elsewhere"): three descrambling tasks,
# one per corpus — positive and negative film-review sentences (sentence polarity) and
# OpenNMT's English news sentences — arriving one at a time (`seqil train --algo elirl
# --config tasks/multitask/configs/elirl.descramble.yaml`). Sources of at most 9 tokens;
# each task's demonstrations are the first 500 training sentences of its corpus.
name: lifelong_descramble
tasks:
  - {name: positive, task: descramble, data: ../shared/data/sentence_polarity/rt-polarity.pos,
     options: {dev_size: 300, test_size: 500, max_source_length: 9, max_target_length: 9},
     max_train_examples: 500}
  - {name: negative, task: descramble, data: ../shared/data/sentence_polarity/rt-polarity.neg,
     options: {dev_size: 300, test_size: 500, max_source_length: 9, max_target_length: 9},
     max_train_examples: 500}
  - {name: opennmt, task: descramble, data: ../shared/data/opennmt_en,
     options: {dev_size: 300, test_size: 500, max_source_length: 9, max_target_length: 9},
     max_train_examples: 500}
