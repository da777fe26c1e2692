# Joint behaviour cloning over a task family: one policy, a task prefix on every source,
# every batch drawn from one task with probability proportional to its training rows.
# `--learner dagger` runs DAgger's rounds over the family instead (DAgger's options apply).
task: multitask
family: tasks/multitask/families/wikiann_descramble.yaml
learner: bc
task_batching: per_task
task_sampling: proportional
learning_rate: 0.003
per_device_train_batch_size: 16
max_steps: 1500
