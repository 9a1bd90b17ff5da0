# @package _global_
# MAPPO on the intersection: PPO's settings there (ppo_intersection.yaml).
defaults:
  - ppo_intersection
