defaults:
  - scenario_schema
name: intersection_unsignalised
params: {}
