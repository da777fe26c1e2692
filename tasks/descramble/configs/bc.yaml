# Behaviour cloning (teacher forcing) on word descrambling.
task: descramble
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
bag_constrained: true
