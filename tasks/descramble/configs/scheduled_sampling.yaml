# Scheduled sampling on word descrambling; oracle labels keep the targets consistent after a substitution.
task: descramble
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
bag_constrained: true
epsilon_schedule: linear
epsilon_start: 1.0
epsilon_end: 0.25
labels_from: oracle
model_pass: sequential  # the model's tokens from a greedy decode of the mixed prefix
