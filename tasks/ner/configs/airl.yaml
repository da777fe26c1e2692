# AIRL (Fu et al. 2018) on named-entity tagging: reward f − log π(a | s),
# f = g(s, a) + γ h(s') − h(s), D = σ(f − log π) trained with expert = 1.
task: ner
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
reward_learning_rate: 0.001
reward_hidden: 128
reward_updates: 1
