# AggreVaTe with the exact Hamming cost-to-go as soft targets.
task: ner
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
rounds: 4
beta_schedule: exponential
beta_p: 0.5
temperature: 0.5
cost_estimate: auto
