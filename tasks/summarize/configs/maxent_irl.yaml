# MaxEnt IRL (Ziebart et al. 2008) on summarisation: ascend the demonstrations' log-likelihood
# under p(ζ) ∝ exp R(ζ); the policy is trained on r − log π (entropy_weight 1).
# Z by importance sampling the policy (maxent_estimator auto = sampled: guided cost
# learning), r a linear head on the shared pair features.
task: summarize
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
reward_learning_rate: 0.001
reward_hidden: 128
reward_updates: 1
maxent_estimator: auto
entropy_weight: 1.0
