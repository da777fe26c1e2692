# AggreVaTe with the exact Hamming cost-to-go as soft targets.
task: ner
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
rounds: 4
beta_schedule: exponential
beta_p: 0.5
# τ in units of the state's smallest cost gap (AggreVaTeConfig.temperature). Hamming: every
# wrong tag costs exactly one more than the gold one, so the gold tag keeps
# 1 / (1 + (n_tags − 1) e^(−1/τ)) of the mass: 0.2 gives 92 % among WNUT-17's 13 tags and
# 96 % among WikiANN's 7 (0.5 would leave 38 %: close to label smoothing over the tags).
temperature: 0.2
cost_estimate: auto
