# MIXER (Ranzato et al. 2016): ML on the first m - delta tokens, REINFORCE on the rest, on named-entity tagging.
task: ner
num_train_epochs: 10
learning_rate: 0.0005
per_device_train_batch_size: 32
reward: span_margin
mixer_delta_start: 2
mixer_delta_increment: 2
mixer_delta_every: 200
