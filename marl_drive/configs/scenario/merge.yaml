defaults:
  - scenario_schema
name: merge
params: {}
