defaults:
  - model_schema
share_params: true
hidden: 64
depth: 2
