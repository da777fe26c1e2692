{
  "name": "descramble_opennmt",
  "tasks": [
    {
      "name": "descramble_opennmt",
      "task": "descramble",
      "data": "../shared/data/opennmt_en",
      "options": {
        "dev_size": 1000,
        "test_size": 2000,
        "max_source_length": 9,
        "max_target_length": 9
      },
      "weight": 1.0,
      "max_train_examples": 4000,
      "metric": "token_kendall_tau"
    }
  ]
}
