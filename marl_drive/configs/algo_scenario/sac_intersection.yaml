# @package _global_
# Discrete SAC on the intersection: 3-step returns, prioritised replay with 64 updates per
# batch, and a temperature with its own learning rate that holds a lower entropy
# (docs/results.md).
#
# With the defaults (one step, uniform replay, the temperature on the networks' learning
# rate, an entropy target of 0.98 ln 4) the policy stays close to uniform over the four lane
# actions for the whole run and ends below `random`. 3-step returns and prioritised replay
# bring the rare collisions into the critics' targets, as for DQN; a target entropy of 0.7
# nats, reached with alpha's own rate of 0.01, lets the policy commit to keeping its lane
# and braking behind the queue. That target is for the four lane actions only; with
# continuous actions it stays the default, -(action dimensions).
buffer:
  prioritized: true
algo:
  updates_per_batch: 64
  n_steps: 3
  alpha_lr: 0.01
  target_entropy: ${lane_only:${env.action},0.7}  # lane actions only: null (the default) for a Box
