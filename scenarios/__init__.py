"""The shipped scenario files, installed with testudo (see testudo.scenario.find_scenario)."""
