"""The shipped scenario files, installed with testudo (see testudo.model.scenario.find_scenario)."""
