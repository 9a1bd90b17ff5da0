"""The one exception the scenarios package raises for bad user input."""


class ScenarioError(ValueError):
    """A scenario name, path, parameter or mission is invalid (raised before SUMO starts)."""
