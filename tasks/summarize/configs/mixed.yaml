# Mixed ML + RL (Paulus et al. 2017): gamma = the RL share, on summarisation.
task: summarize
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 16
reward: rougeL
gamma: 0.9984
