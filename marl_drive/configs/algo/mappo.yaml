# PPO with a centralised critic (MAPPO): each ego's value sees every live ego's observation.
defaults:
  - ppo_schema
centralised_critic: true
