# Self-critical sequence training (start it from an MLE run: --model RUN), on summarisation.
task: summarize
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 16
reward: rougeL
