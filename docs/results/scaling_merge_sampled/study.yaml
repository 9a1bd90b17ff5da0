name: scaling_merge_sampled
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
late_points: 3
eval_deterministic: false
thresholds:
- 0.7
- 0.9
parallel: 2
baselines: []
root: /tmp/study
train_args: []
timeout_s: 0.0
