# em_mixture over a pool of unlabelled experts (issue 21 §1): K = 2 clusters started from
# one BC policy (500 steps) and a k-means of the sources' TF-IDF, 200 Adam steps per
# cluster per M-step, at most 8 iterations, the generalised-EM check on.
task: pooled
family: tasks/multitask/families/pool_ner.yaml
clusters: 2
init: kmeans
init_steps: 500
m_step_steps: 200
em_iterations: 8
tolerance: 0.001
m_step_check: true
vocab_size: 32000
min_frequency: 2
max_eval_examples: 200
