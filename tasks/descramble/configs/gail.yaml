# GAIL (Ho & Ermon 2016) on word descrambling: reward −log D(s, a), D a discriminator
# trained between the policy's pairs (1) and the expert's (0).
task: descramble
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
reward_learning_rate: 0.001
reward_hidden: 128
reward_updates: 1
bag_constrained: true
