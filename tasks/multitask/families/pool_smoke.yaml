# A pool of two unlabelled experts on the embedded data (no files needed): for smoke runs
# and tests of em_mixture. Two annotators of the same synthetic NER sentences, one tagging
# persons only, the other locations only: the sources do not tell them apart, only the
# demonstrations do (so init perturbed_bc). The embedded NER sample is synthetic.
name: pool_smoke
tasks:
  - name: persons
    task: ner
    options: {entity_types: [person]}
  - name: locations
    task: ner
    options: {entity_types: [location]}
