# GNMT's mixed objective (Wu et al. 2016): alpha = the ML weight, on named-entity tagging.
task: ner
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 32
reward: span_margin
alpha: 0.017
