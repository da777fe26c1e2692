# Lifelong IRL (issue 21 §2): seven tasks of one lattice, WikiANN-en tagging restricted to
# every non-empty subset of its entity types (the other types tagged O), arriving one at a
# time (`seqil train --algo elirl --family tasks/multitask/families/lifelong_ner.yaml`;
# the order is drawn from the seed unless --task-order is given). Each task's
# demonstrations are the first 500 training sentences under its own annotation.
name: lifelong_ner
tasks:
  - {name: per, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [PER]}, max_train_examples: 500}
  - {name: loc, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [LOC]}, max_train_examples: 500}
  - {name: org, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [ORG]}, max_train_examples: 500}
  - {name: per_loc, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [PER, LOC]}, max_train_examples: 500}
  - {name: per_org, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [PER, ORG]}, max_train_examples: 500}
  - {name: loc_org, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [LOC, ORG]}, max_train_examples: 500}
  - {name: all, task: ner, data: ../shared/data/wikiann_en,
     options: {entity_types: [PER, LOC, ORG]}, max_train_examples: 500}
