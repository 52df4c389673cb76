"""The random inputs of the batched engine (agents/batched.py): the reference streams of the
per-agent loop (agents/noise.py, agents/attack_streams.py) read run by run, or fast draws from one
generator per chunk of runs (statistically the same, not the reference's numbers)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from testudo.agents.attack_streams import (
    attack_chains,
    chain_rng,
    model_streams,
    model_units,
    model_widths,
)
from testudo.agents.noise import Stream, noise_rng, stream
from testudo.model.scenario import Scenario


@dataclasses.dataclass(frozen=True, eq=False)
class Draws:
    """The random inputs of R runs.

    Attributes:
        normals: [run, agent, step, l + n] standard normals: v(k) in the first l, w(k) in the
            last n, the order in which AgentCore draws them.
        uniforms: [run, chain, step] uniforms on [0, 1): one per attack chain and step, the
            chains in :func:`attack_chains` order.
        models: per fault model (scenario.attack.models order), [run, unit, step, width]
            uniforms (testudo.agents.attack_models).
    """

    normals: np.ndarray
    uniforms: np.ndarray
    models: tuple[np.ndarray, ...] = ()

    @property
    def runs(self) -> int:
        """R, the number of runs drawn."""
        return self.normals.shape[0]

    def take(self, lo: int, hi: int) -> Draws:
        """Runs lo..hi-1 of these draws (views, not copies).

        Args:
            lo: the first run.
            hi: one past the last run.
        """
        return Draws(
            self.normals[lo:hi], self.uniforms[lo:hi], tuple(m[lo:hi] for m in self.models)
        )


def reference_draws(scenario: Scenario, runs: Sequence[int]) -> Draws:
    """The reference streams (agents/noise.py) of the given Monte Carlo run indices."""
    dyn, T, seed = scenario.dynamics, scenario.run.steps, scenario.run.seed
    chains = attack_chains(scenario)
    normals = np.empty((len(runs), len(scenario.agents), T, dyn.l + dyn.n))
    uniforms = np.empty((len(runs), len(chains), T))
    for a, r in enumerate(runs):
        for i in scenario.agent_ids:
            normals[a, i] = noise_rng(seed, r, i).standard_normal((T, dyn.l + dyn.n))
        for c, key in enumerate(chains):
            uniforms[a, c] = chain_rng(scenario, r, key).random(T)
    models = _model_arrays(scenario, len(runs))
    for a, r in enumerate(runs):
        for arr, gens in zip(models, model_streams(scenario, r), strict=True):
            for u, g in enumerate(gens):
                arr[a, u] = g.random((T, arr.shape[-1]))
    return Draws(normals, uniforms, tuple(models))


def _model_arrays(scenario: Scenario, runs: int) -> list[np.ndarray]:
    T, models = scenario.run.steps, scenario.attack.models
    widths = model_widths(scenario)
    return [np.empty((runs, len(model_units(scenario, m)), T, w))
            for m, w in zip(models, widths, strict=True)]  # fmt: skip


def fast_draws(scenario: Scenario, runs: Sequence[int]) -> Draws:
    """Draws from one generator keyed by (seed, first run, count): not the reference streams."""
    dyn, T = scenario.dynamics, scenario.run.steps
    rng = stream(Stream.FAST, scenario.run.seed, int(runs[0]) if len(runs) else 0, len(runs))
    normals = rng.standard_normal((len(runs), len(scenario.agents), T, dyn.l + dyn.n))
    uniforms = rng.random((len(runs), len(attack_chains(scenario)), T))
    models = tuple(rng.random(a.shape) for a in _model_arrays(scenario, len(runs)))
    return Draws(normals, uniforms, models)
