# Random expert distillation (Wang et al. 2019) on named-entity tagging: reward exp(−σ‖f̂(s, a) − f(s, a)‖²),
# f a fixed random network, f̂ trained on expert pairs only; σ = 1 / the first expert error.
task: ner
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
reward_learning_rate: 0.001
reward_hidden: 128
reward_updates: 1
red_output_dim: 32
