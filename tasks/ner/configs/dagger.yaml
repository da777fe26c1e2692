# DAgger on named-entity tagging: the same gradient-step budget as bc.yaml, over 4 rounds.
task: ner
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
rounds: 4
beta_schedule: exponential
beta_p: 0.5
mixing: state
rollin_sample: false
