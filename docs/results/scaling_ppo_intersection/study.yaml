name: scaling_ppo_intersection
n_agents:
- 1
- 2
- 4
- 8
- 16
share_params:
- true
- false
seeds:
- 0
- 1
algo: ppo
scenario: intersection
frames: 10000
env_steps: 300
eval_episodes: 3
eval_points: 3
root: study
train_args:
- model=small
timeout_s: 0.0
