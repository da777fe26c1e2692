{
  "name": "wikiann_per",
  "tasks": [
    {
      "name": "wikiann_per",
      "task": "ner",
      "data": "../shared/data/wikiann_en",
      "options": {
        "entity_types": [
          "PER"
        ]
      },
      "weight": 1.0,
      "max_train_examples": 4000,
      "metric": "span_f1"
    }
  ]
}
