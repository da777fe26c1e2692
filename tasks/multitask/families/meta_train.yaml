# The meta-training family of the few-shot study (issue 20 §2): eight tasks from the shared
# data. WikiANN-en tagging restricted to entity-type subsets (each subset a task, the other
# types O; the first 2,000 training sentences each) and descrambling per corpus (the
# positive and the negative sentences of the polarity data as two corpora, first 8 tokens).
# Held out for meta-testing, as whole tasks: meta_test.yaml (a new type combination, a new
# corpus, and WNUT-17: a new domain with new entity types).
name: meta_train
tasks:
  - {name: wikiann_per, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [PER]}, max_train_examples: 2000}
  - {name: wikiann_loc, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [LOC]}, max_train_examples: 2000}
  - {name: wikiann_org, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [ORG]}, max_train_examples: 2000}
  - {name: wikiann_per_loc, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [PER, LOC]}, max_train_examples: 2000}
  - {name: wikiann_loc_org, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [LOC, ORG]}, max_train_examples: 2000}
  - {name: wikiann_all, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [PER, LOC, ORG]}, max_train_examples: 2000}
  - name: descramble_pos
    task: descramble
    data: ../shared/data/sentence_polarity/rt-polarity.pos
    options: {dev_size: 500, test_size: 1000, max_source_length: 9, max_target_length: 9}
    max_train_examples: 2000
  - name: descramble_neg
    task: descramble
    data: ../shared/data/sentence_polarity/rt-polarity.neg
    options: {dev_size: 500, test_size: 1000, max_source_length: 9, max_target_length: 9}
    max_train_examples: 2000
