# Behaviour cloning (teacher forcing) on word descrambling: the recipe of issue 32
# (tasks/descramble/README.md). Decoding only the words still in the source's bag
# (bag_constrained), the softmax over the bag only (action_softmax auto, the candidate
# head); d_model 128, batch 32, learning rate 3e-3 decayed linearly to 0, 12 epochs
# (6,612 steps on polarity + OpenNMT's 17.6k training sentences), no dropout (chosen on
# dev by the sweep in studies/results/descramble_recipe/: +0.016 token tau at 12 epochs).
task: descramble
d_model: 128
num_train_epochs: 12
learning_rate: 0.003
per_device_train_batch_size: 32
bag_constrained: true
dropout_rate: 0.0
