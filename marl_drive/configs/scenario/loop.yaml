defaults:
  - scenario_schema
name: loop
params: {}
