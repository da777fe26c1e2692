# kNN imitation on summarisation: store the expert's (decoder state, action) pairs of every
# training reference and act by the majority action of the k nearest stored states.
# The decoder states come from a frozen BC policy: pass a `seqil train --algo bc` run
# folder as --model, or leave it unset to train BC here first with bc.yaml's recipe.
task: summarize
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 16
k: 5
tie_epsilon: 0.0001
index: auto
