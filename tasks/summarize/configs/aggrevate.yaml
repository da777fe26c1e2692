# AggreVaTe with the exact ROUGE-L cost-to-go as soft targets.
task: summarize
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 16
rounds: 4
beta_schedule: exponential
beta_p: 0.5
# τ in units of the state's smallest cost gap (AggreVaTeConfig.temperature). The allowed
# set is nearly the whole vocabulary and almost every token there is exactly one gap (one
# ROUGE-L unit, about 0.02) worse than the best, so the best keeps
# 1 / (1 + (V − 1) e^(−1/τ)): 0.08 leaves 97 % on it with the default 8,000-word vocabulary
# (0.2 would leave 2 %, the rest spread evenly over tokens that are all equally wrong).
temperature: 0.08
cost_estimate: auto
