{
  "name": "wikiann_org",
  "tasks": [
    {
      "name": "wikiann_org",
      "task": "ner",
      "data": "../shared/data/wikiann_en",
      "options": {
        "entity_types": [
          "ORG"
        ]
      },
      "weight": 1.0,
      "max_train_examples": 4000,
      "metric": "span_f1"
    }
  ]
}
