# BC-regularised constant reward: one r = 1 RL step, then one teacher-forcing step, on summarisation.
task: summarize
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
rl_steps: 1
bc_steps: 1
