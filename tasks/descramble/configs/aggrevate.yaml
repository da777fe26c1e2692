# AggreVaTe with the exact Kendall-tau cost-to-go as soft targets.
task: descramble
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
bag_constrained: true
rounds: 4
beta_schedule: exponential
beta_p: 0.5
# τ in units of the state's smallest cost gap (AggreVaTeConfig.temperature). Kendall-τ costs
# are graded (a word placed before k words that belong before it costs k more discordant
# pairs), so a softer target carries which words are nearly right: 0.5 gives the word one
# pair worse e^(−2) ≈ 14 % of the best's weight, over the words left in the bag only; the
# best word keeps about 87 % of the mass on average (the embedded data, half-learner
# roll-ins). The default 0.2 would make it 99 %: nearly DAgger's hard label.
temperature: 0.5
cost_estimate: auto
