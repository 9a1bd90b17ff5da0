# @package _global_
# The signalised junction, with the training settings under which PPO reaches the `sumo`
# driver's success with collisions at most 0.02 (docs/results.md, "What limits the
# intersection"): the egos decide every 0.5 s (5 SUMO steps) for 60 s, an ego that has not
# arrived by then has failed (the time limit terminates, so waiting costs), a collision costs
# -300, and the egos see the traffic light ahead, the vehicles they would conflict with in
# the junction, and the time left. Each can be overridden, e.g. scenario.params.action_repeat=1.
defaults:
  - /scenario/scenario_schema@scenario
  - _self_
scenario:
  name: intersection
  params:
    action_repeat: 5
    episode_steps: 120
env:
  observations: [ego, neighbors, waypoints, events, signals, junction_foes, time_left]
  overrides:
    done_on:
      reached_max_steps: true
    reward_weights:
      collision: -300.0
