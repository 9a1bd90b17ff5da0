# @package _global_
# DQN on the intersection: prioritised replay and 64 updates per batch, so that the rare
# collisions are replayed often enough for the critic to see them coming (docs/results.md).
buffer:
  prioritized: true
algo:
  updates_per_batch: 64
