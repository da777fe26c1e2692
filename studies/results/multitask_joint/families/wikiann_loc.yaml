{
  "name": "wikiann_loc",
  "tasks": [
    {
      "name": "wikiann_loc",
      "task": "ner",
      "data": "../shared/data/wikiann_en",
      "options": {
        "entity_types": [
          "LOC"
        ]
      },
      "weight": 1.0,
      "max_train_examples": 4000,
      "metric": "span_f1"
    }
  ]
}
