# Double DQN on lane actions, epsilon-greedy exploration, hard target updates.
defaults:
  - dqn_schema
