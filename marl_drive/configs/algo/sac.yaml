# SAC (continuous actions) or discrete SAC (lane actions): twin Q, learned alpha, soft targets.
defaults:
  - sac_schema
