# elirl in the sampled form over three descrambling corpora (issue 21 §2): one frozen policy
# (BC, 2,000 steps on the first task of the order: at 500 its greedy output was below the
# copied source on average, validation split) gives the pair features φ(s, a) and the
# proposal; per task a sampled MaxEnt IRL fit over 8 samples per source (100 L-BFGS
# iterations) and that objective's exact Hessian on 256 demonstrations, a k = 2 basis,
# μ = 0.1; each source decoded by the candidate (greedy output or a sample) of highest
# (L s)ᵀμ. `--method independent|sequential|joint` runs a comparison on the same
# features, samples and fits.
task: pooled
family: tasks/multitask/families/lifelong_descramble.yaml
method: elirl
metric: token_kendall_tau
candidates: 8
basis_size: 2
sparsity: 0.1
basis_ridge: 0.001
reverse_transfer: false
irl_steps: 100
reward_ridge: 0.01
hessian_examples: 256
encoder_steps: 2000
max_eval_examples: 300
