# BC-regularised RED on named-entity tagging: one RL step on exp(−σ‖f̂ − f‖²), then one
# teacher-forcing step.
task: ner
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
reward_learning_rate: 0.001
reward_hidden: 128
reward_updates: 1
red_output_dim: 32
rl_steps: 1
bc_steps: 1
