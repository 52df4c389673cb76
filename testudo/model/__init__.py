"""The model, layer 1: the scenario, its schema and attack config, the messages, the
errors and the controller API. Plain data and checks; no maths, no transport.

Import each from its module (testudo.model.scenario, ...); the public names are re-exported
by the package testudo itself.
"""
