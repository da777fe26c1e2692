# Mixed ML + RL (Paulus et al. 2017): gamma = the RL share, on word descrambling.
task: descramble
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 32
bag_constrained: true
reward: neg_oracle_loss
gamma: 0.9984
