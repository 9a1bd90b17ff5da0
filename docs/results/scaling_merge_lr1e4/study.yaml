name: scaling_merge_lr1e4
n_agents:
- 16
- 32
share_params:
- true
seeds:
- 0
- 1
- 2
algo:
- ppo
scenario: merge
frames: 200000
num_envs: 8
respawn: true
env_steps: 300
eval_episodes: 20
eval_points: 5
thresholds:
- 0.7
- 0.9
parallel: 2
baselines: []
root: /tmp/study
train_args:
- algo.lr=0.0001
timeout_s: 0.0
