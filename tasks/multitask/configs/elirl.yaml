# elirl over the seven WikiANN entity-type tasks (issue 21 §2): one frozen encoder (a BC
# policy, 500 steps on the first task of the order), per task an exact MaxEnt IRL fit
# (100 L-BFGS iterations) and its Hessian on 128 demonstrations (the Hessian is most of a
# task's cost), a k = 3 basis, μ = 0.1.
# The task order is drawn from the seed. `--method independent|sequential|joint` runs a
# comparison on the same features and fits.
task: pooled
family: tasks/multitask/families/lifelong_ner.yaml
method: elirl
basis_size: 3
sparsity: 0.1
basis_ridge: 0.001
reverse_transfer: false
irl_steps: 100
reward_ridge: 0.01
hessian_examples: 128
encoder_steps: 500
max_eval_examples: 500
