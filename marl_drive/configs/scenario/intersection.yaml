defaults:
  - scenario_schema
name: intersection
params: {}
