defaults:
  - scenario_schema
name: roundabout
params: {}
