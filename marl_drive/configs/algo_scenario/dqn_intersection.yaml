# @package _global_
# DQN on the intersection: prioritised replay with 64 updates per batch, 3-step returns and
# reaching the time limit at -100 (docs/results.md).
#
# Prioritised replay, so that the rare collisions are replayed often enough for the critic
# to see them coming; 3-step returns, so that a collision reaches the values of the steps
# before it; the time-out penalty, so that waiting out the green light is no safe harbour.
buffer:
  prioritized: true
algo:
  updates_per_batch: 64
  n_steps: 3
env:
  overrides:
    reward_weights:
      time_out: -100
