# DRIL (Brantley et al. 2020) on summarisation: an ensemble of 5 BC policies on bootstrap
# resamples (BC's epochs and learning rate); reward −C_clip, C_clip = ±1 around the 0.98
# quantile of the ensemble's variance on expert pairs; one RL step, then one BC step.
task: summarize
num_train_epochs: 3
learning_rate: 0.0005
per_device_train_batch_size: 16
samples_per_source: 4
ensemble_size: 5
ensemble_epochs: 10.0
ensemble_learning_rate: 0.001
dril_quantile: 0.98
# One q over the expert's pairs: nearly the whole vocabulary is allowed at every state, so
# the per-action rule (one quantile per action over states × vocabulary values, about 3e8
# here) does not fit in memory.
dril_threshold: single
rl_steps: 1
bc_steps: 1
