# fomaml over the meta-training family (issue 20 §2): 3 inner SGD steps (α = 0.1) on 8 support
# demonstrations per task, 4 tasks per outer step.
task: multitask
family: tasks/multitask/families/meta_train.yaml
inner_steps: 3
inner_lr: 0.1
support_size: 8
query_size: 8
meta_batch: 4
learning_rate: 0.001
max_steps: 100
