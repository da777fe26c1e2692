# GNMT's mixed objective (Wu et al. 2016): alpha = the ML weight, on summarisation.
task: summarize
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 16
reward: gleu
alpha: 0.017
