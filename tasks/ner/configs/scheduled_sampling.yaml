# Scheduled sampling on named-entity tagging; with the Hamming loss the oracle's labels are the reference's.
task: ner
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
epsilon_schedule: linear
epsilon_start: 1.0
epsilon_end: 0.25
labels_from: oracle
model_pass: sequential  # the model's tokens from a greedy decode of the mixed prefix
