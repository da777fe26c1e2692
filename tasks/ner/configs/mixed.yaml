# Mixed ML + RL (Paulus et al. 2017): gamma = the RL share, on named-entity tagging.
task: ner
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 32
reward: span_margin
gamma: 0.9984
