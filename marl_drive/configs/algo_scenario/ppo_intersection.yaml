# @package _global_
# PPO on the intersection: 4,000 env steps per iteration in minibatches of 1,024, which
# collide less than 1,000-step batches in 256-step minibatches (docs/results.md).
collector:
  frames_per_batch: 4000
algo:
  minibatch_size: 1024
