# qlearn sweep examples/sweep_cartpole.yaml [--backend ray]
# 2 learning rates x 2 target-update periods = 4 trials, 2 vmapped seeds each.
name: cartpole-lr-target
env: CartPole-v1
seeds: 2
search: grid
base:
  total_steps: 20000
  eval_period: 2000
  checkpoint_period: 10000
space:
  learning_rate: [1.0e-2, 3.0e-3]
  target_update_period: [200, 800]
resources: {num_cpus: 1, num_gpus: 0}
max_retries: 3
