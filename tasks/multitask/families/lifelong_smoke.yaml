# Three lattice tasks on the embedded data (no files needed): for smoke runs and tests of
# elirl. The embedded NER sample is synthetic (templates over WNUT-17's types).
name: lifelong_smoke
tasks:
  - name: person
    task: ner
    options: {entity_types: [person]}
  - name: location
    task: ner
    options: {entity_types: [location]}
  - name: person_location
    task: ner
    options: {entity_types: [person, location]}
