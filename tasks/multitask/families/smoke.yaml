# A three-task family on the embedded data (no files needed): for smoke runs and tests.
# The embedded NER sample is synthetic (templates over WNUT-17's types), not real data.
name: smoke
tasks:
  - name: ner_person
    task: ner
    options: {entity_types: [person]}
  - name: ner_location
    task: ner
    options: {entity_types: [location]}
  - name: descramble_pydoc
    task: descramble
    options: {max_source_length: 9, max_target_length: 9}
