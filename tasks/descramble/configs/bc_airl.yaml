# BC-regularised AIRL on word descrambling: one f − log π RL step, then one
# teacher-forcing step.
task: descramble
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
reward_learning_rate: 0.001
reward_hidden: 128
reward_updates: 1
rl_steps: 1
bc_steps: 1
bag_constrained: true
