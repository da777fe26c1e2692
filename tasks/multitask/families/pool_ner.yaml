# Unlabelled experts (issue 21 §1): WikiANN and WNUT-17 tagging pooled without their origin
# (`seqil train --algo em_mixture --family tasks/multitask/families/pool_ner.yaml`).
# Two annotation schemes (PER / LOC / ORG against WNUT-17's six lower-case types) and two
# domains (Wikipedia against tweets); the policy's tags are both schemes'.
name: pool_ner
tasks:
  - {name: wikiann, task: ner, data: ../shared/data/wikiann_en, max_train_examples: 3394}
  - {name: wnut17, task: ner, data: ../shared/data/wnut17}
