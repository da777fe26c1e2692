# Constant reward r = 1 (the study's control): the token-level RL update alone, on summarisation.
task: summarize
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
