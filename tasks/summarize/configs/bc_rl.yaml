# BC-regularised RL: one self-critical step, then one teacher-forcing step, on summarisation.
task: summarize
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 16
reward: rougeL
rl_steps: 1
bc_steps: 1
