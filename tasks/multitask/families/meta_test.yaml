# The held-out tasks of the few-shot study: adapted to from k demonstrations
# (`seqil adapt --family tasks/multitask/families/meta_test.yaml --task NAME --shots k`).
# - wikiann_per_org: a combination of entity types no meta-training task has;
# - descramble_opennmt: descrambling on a corpus none was trained on;
# - wnut17: transfer to a new domain (tweets) with new entity types (six WNUT-17 types, of
#   which only person / location resemble WikiANN's): its tags are new tokens.
name: meta_test
tasks:
  - {name: wikiann_per_org, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [PER, ORG]}}
  - name: descramble_opennmt
    task: descramble
    data: ../shared/data/opennmt_en
    options: {dev_size: 1000, test_size: 2000, max_source_length: 9, max_target_length: 9}
  - {name: wnut17, task: ner, data: ../shared/data/wnut17}
