"""The reference random streams of the attack: which generator feeds each chain and unit.

One generator per Bernoulli chain (a receiver, or a directed edge with scope "link") and per
unit of each fault model (its receivers or links; a delay model's are always edges), seeded
per (seed, run, unit) by testudo.agents.noise. The per-agent loop (testudo.agents.dos.AttackModel)
draws from them step by step; the batched engine reads the same streams run by run
(agents/batched_draws.py), so both see the same uniforms.
"""

from __future__ import annotations

import numpy as np

from testudo.agents.attack_models import process_of
from testudo.agents.delivery import Links
from testudo.agents.noise import Stream, attack_rng, link_rng, model_rng
from testudo.model.attack_config import BudgetDoS, DelayModel, FaultModel, MarkovLoss
from testudo.model.scenario import Scenario

_TAGS = {MarkovLoss: Stream.MARKOV, BudgetDoS: Stream.BUDGET, DelayModel: Stream.DELAY}


def attack_chains(scenario: Scenario) -> tuple:
    """The attack chains in order: followers 1..N (scope "receiver") or the directed edges
    (sender, receiver) in :class:`Links` order (scope "link")."""
    if scenario.attack.scope == "receiver":
        return tuple(a.id for a in scenario.agents[1:])
    return Links.of(scenario).pairs


def chain_rng(scenario: Scenario, run: int, chain) -> np.random.Generator:
    """The reference stream of one attack chain (a receiver id or a (sender, receiver) pair)."""
    seed = scenario.run.seed
    return attack_rng(seed, run, chain) if isinstance(chain, int) else link_rng(seed, run, *chain)


def model_units(scenario: Scenario, cfg: FaultModel) -> tuple:
    """The units of a fault model: its receivers or links; a delay model's are always edges
    (in :class:`Links` order)."""
    if not isinstance(cfg, DelayModel) or cfg.reach.scope == "link":
        return cfg.reach.units
    return tuple(p for p in Links.of(scenario).pairs if p[1] in cfg.reach.targets)


def model_streams(scenario: Scenario, run: int) -> list[list[np.random.Generator]]:
    """The reference streams of every fault model (scenario.attack.models order), per unit."""
    out, index = [], dict.fromkeys(_TAGS, 0)
    for cfg in scenario.attack.models:
        kind = type(cfg)
        out.append([model_rng(_TAGS[kind], scenario.run.seed, run, index[kind], u)
                    for u in model_units(scenario, cfg)])  # fmt: skip
        index[kind] += 1
    return out


def model_widths(scenario: Scenario) -> list[int]:
    """Uniforms per unit and step of every fault model."""
    return [process_of(cfg, 1, 1).width for cfg in scenario.attack.models]
