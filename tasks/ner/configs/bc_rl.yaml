# BC-regularised RL: one self-critical step, then one teacher-forcing step, on named-entity tagging.
task: ner
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 32
reward: span_margin
rl_steps: 1
bc_steps: 1
