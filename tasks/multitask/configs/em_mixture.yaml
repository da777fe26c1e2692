# em_mixture over a pool of unlabelled experts (issue 21 §1): K = 2 clusters started from
# one BC policy (300 steps) and a k-means of the sources' character-n-gram TF-IDF, 150 Adam
# steps per cluster per M-step, at most 6 iterations (at most 2,100 steps in all), the
# generalised-EM check on.
task: pooled
family: tasks/multitask/families/pool_ner.yaml
clusters: 2
init: kmeans
kmeans_features: char
init_steps: 300
m_step_steps: 150
em_iterations: 6
tolerance: 0.001
m_step_check: true
vocab_size: 32000
min_frequency: 2
max_eval_examples: 200
