name: scaling_intersection
n_agents:
- 1
- 2
- 4
- 8
- 16
- 32
share_params:
- true
- false
seeds:
- 0
- 1
- 2
algo:
- ppo
- mappo
scenario: intersection_plain
frames: 50000
num_envs: 8
respawn: true
env_steps: 300
eval_episodes: 20
eval_points: 3
thresholds:
- 0.7
- 0.9
parallel: 2
baselines:
- sumo
- keep_lane
root: /tmp/study
train_args: []
timeout_s: 0.0
