# Behaviour cloning (teacher forcing) on named-entity tagging.
task: ner
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
