name: scaling_merge_mappo_independent
n_agents:
- 1
- 2
- 4
- 8
- 16
- 32
share_params:
- false
seeds:
- 0
- 1
- 2
algo: mappo
scenario: merge
frames: 50000
num_envs: 8
respawn: true
env_steps: 300
eval_episodes: 20
eval_points: 3
late_points: 3
eval_deterministic: true
thresholds:
- 0.7
- 0.9
parallel: 2
baselines: []
root: study
train_args: []
timeout_s: 0.0
