# Self-critical sequence training (start it from an MLE run: --model RUN), on named-entity tagging.
task: ner
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 32
reward: span_margin
