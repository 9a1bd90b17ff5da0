# marl-drive train algo=ppo scenario=merge env.n_agents=4 collector.total_frames=200000 ...
defaults:
  - train_schema
  - algo: ppo
  - scenario: loop
  - model: mlp
  - logger: default
  - _self_
