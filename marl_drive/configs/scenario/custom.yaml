# your own network: scenario=custom scenario.name=/path/to/map.net.xml (or .sumocfg)
defaults:
  - scenario_schema
name: ???
params: {}
