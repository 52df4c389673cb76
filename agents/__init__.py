"""The control maths of the paper, transport-free, and the drivers that run it.

Import the modules directly (`from agents.core import AgentCore`). This package re-exports
nothing on purpose: a process that needs only `agents.noise` (the attack proxy) must not pay
for scipy and filterpy at start-up, which eager re-exports here would make it do.

- core: one agent (plant (1), transformation (3)-(5), observer (6), predictor (7)-(8),
  protocol (9)); transform, observer, predictor, protocol, noise: its parts;
- theory: Theorem 1; design, robust_design: gains; estimation: the observer's honest error;
- simulate: the reference in-process simulator; batched: the vectorised Monte Carlo engine;
- process: the Zenoh agent process.
"""
