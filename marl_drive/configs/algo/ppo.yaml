# Clipped PPO + GAE with a critic per ego (IPPO).
defaults:
  - ppo_schema
