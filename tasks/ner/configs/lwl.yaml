# Locally weighted learning on named-entity tagging: the kNN store (knn.yaml), acting by a
# Gaussian-kernel-weighted vote of the k nearest stored states; the bandwidth is the median
# distance from a stored state to its k nearest others unless --bandwidth sets it.
# Decoder states from a frozen BC policy: --model RUN (a bc, knn or lwl run folder), or
# unset to train BC here first with bc.yaml's recipe.
task: ner
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 32
k: 16
kernel: gaussian
tie_epsilon: 0.0001
index: auto
