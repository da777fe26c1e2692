# Unlabelled experts (issue 21 §1): descrambling demonstrations of two corpora pooled
# without their origin (`seqil train --algo em_mixture --family
# tasks/multitask/families/pool_descramble.yaml`): film-review sentences (both polarities)
# and OpenNMT's English news sentences.
name: pool_descramble
tasks:
  - name: polarity
    task: descramble
    data: ../shared/data/sentence_polarity/rt-polarity.pos,../shared/data/sentence_polarity/rt-polarity.neg
    options: {dev_size: 500, test_size: 1000, max_source_length: 9, max_target_length: 9}
    max_train_examples: 3000
  - name: opennmt
    task: descramble
    data: ../shared/data/opennmt_en
    options: {dev_size: 500, test_size: 1000, max_source_length: 9, max_target_length: 9}
    max_train_examples: 3000
