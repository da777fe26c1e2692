# AggreVaTe with the exact ROUGE-L cost-to-go as soft targets.
task: summarize
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 16
rounds: 4
beta_schedule: exponential
beta_p: 0.5
temperature: 0.5
cost_estimate: auto
