# The signalised junction with the training settings every other scenario has (a decision every
# SUMO step for 600 steps, a truncating time limit, collisions -100, the default observations,
# PPO's 1,000-step batches): those of the results and studies made before the intersection's own.
defaults:
  - scenario_schema
name: intersection
params: {}
