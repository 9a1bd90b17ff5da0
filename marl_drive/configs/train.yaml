# marl-drive train algo=ppo scenario=merge env.n_agents=4 collector.total_frames=200000 ...
defaults:
  - train_schema
  - algo: ppo
  - scenario: loop
  - model: mlp
  - logger: default
  # settings of one algorithm on one scenario (algo_scenario/ALGO_SCENARIO.yaml), where there are any
  - optional algo_scenario: ${algo}_${scenario}
  - _self_
