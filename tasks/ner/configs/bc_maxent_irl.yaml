# MaxEnt IRL with one BC step after every RL step (bc_steps 1) on named-entity tagging
# under p(ζ) ∝ exp R(ζ); the policy is trained on r − log π (entropy_weight 1).
# Z by the forward algorithm on the tag lattice (maxent_estimator auto = exact): r is Markov
# in the previous tag, so p(y) ∝ exp R(y) is a linear-chain CRF.
task: ner
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
reward_learning_rate: 0.001
reward_hidden: 128
reward_updates: 1
maxent_estimator: auto
entropy_weight: 1.0
