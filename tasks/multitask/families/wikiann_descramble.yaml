# Five tasks from the shared data for one policy (issue 20 §1): WikiANN-en tagging split by
# entity type (each task tags one type; the other types are O) and descrambling on two
# corpora. The three tagging tasks share their sentences (the first 4,000 of WikiANN's
# training split), so a joint policy can learn words once and tags per task; the two
# descrambling tasks share nothing with them but the vocabulary's common words.
# Paths are relative to the working directory (the repository root), as for `seqil train`.
name: wikiann_descramble
tasks:
  - name: wikiann_per
    task: ner
    data: ../shared/data/wikiann_en
    options: {entity_types: [PER]}
    max_train_examples: 4000
  - name: wikiann_loc
    task: ner
    data: ../shared/data/wikiann_en
    options: {entity_types: [LOC]}
    max_train_examples: 4000
  - name: wikiann_org
    task: ner
    data: ../shared/data/wikiann_en
    options: {entity_types: [ORG]}
    max_train_examples: 4000
  - name: descramble_polarity
    task: descramble
    data: ../shared/data/sentence_polarity
    options: {dev_size: 1000, test_size: 2000, max_source_length: 9, max_target_length: 9}
    max_train_examples: 4000
  - name: descramble_opennmt
    task: descramble
    data: ../shared/data/opennmt_en
    options: {dev_size: 1000, test_size: 2000, max_source_length: 9, max_target_length: 9}
    max_train_examples: 4000
