# Behaviour cloning (teacher forcing) on named-entity tagging: the plateau recipe of issue 32
# (tasks/ner/README.md, "BC's learning curve"). The default tiny T5 with aligned decoder
# inputs (decoder_alignment auto), the softmax over the tags only (action_softmax auto) and
# word-shape tokens for out-of-vocabulary words (the task's unknown_shapes, on by default);
# d_model 128, batch 32, learning rate 2e-3 decayed linearly to 0; 14.4 epochs = 9,000 steps
# on WikiANN-en's 20,000 training sentences (about 20 min on one CPU thread).
task: ner
d_model: 128
learning_rate: 0.002
per_device_train_batch_size: 32
num_train_epochs: 14.4
