# DAgger on named-entity tagging: the same gradient-step budget as bc.yaml, over 4 rounds.
# One optimizer and one LR schedule span the 4 rounds. `--round-epochs k` instead trains k
# epochs on each round's aggregate (the paper's form): 10·k epochs of the training set in
# all, k·4 of them on reference states; the budget above spends 10·H_4/4 ≈ 5.2 on them.
task: ner
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
rounds: 4
beta_schedule: exponential
beta_p: 0.5
mixing: state
rollin_sample: false
