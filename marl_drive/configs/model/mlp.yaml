# shared or per-ego networks; CNNs are added for image observations automatically
defaults:
  - model_schema
share_params: true
hidden: 128
depth: 2
