"""The in-process simulator: every agent's core and the attack model, driven in one loop.

This is the reference path. It runs the very code the Zenoh agent processes run
(:class:`agents.core.AgentCore`, :class:`network.dos.AttackModel`), in the same order, so
`testudo run` and `testudo simulate --runs 1` give the same states to the last bit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from agents.core import AgentCore, Packet, StateRecord
from network.dos import AttackDecision, AttackModel
from testudo.scenario import Scenario


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """One run: arrays indexed [step, agent, component]; attacked[step, agent] is bool."""

    x: np.ndarray
    z: np.ndarray
    x_hat: np.ndarray
    u: np.ndarray
    attacked: np.ndarray
    sent: np.ndarray
    dropped: np.ndarray


def consensus_error(z: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Mean over followers of ||z_i(k) - z_0(k) - f_i||^2, per step (Definition 1).

    z is [..., step, agent, n]; offsets is [agent, n] with row 0 (the leader) zero.
    """
    err = z[..., 1:, :] - z[..., :1, :] - offsets[1:]
    return np.mean(np.sum(err**2, axis=-1), axis=-1)


def offsets_of(scenario: Scenario) -> np.ndarray:
    return np.array([a.offset for a in scenario.agents])


StepHook = Callable[[int, dict[int, Packet], AttackDecision, list[StateRecord]], None]


def run_once(scenario: Scenario, *, run: int = 0, on_step: StepHook | None = None) -> Trajectory:
    """One closed-loop run of `scenario` (its steps and seed), Monte Carlo index `run`."""
    T, n_agents = scenario.run.steps, len(scenario.agents)
    dyn = scenario.dynamics
    cores = [AgentCore(scenario, i, run=run) for i in scenario.agent_ids]
    attack = AttackModel(scenario, run=run)
    x = np.empty((T, n_agents, dyn.n))
    z, x_hat = np.empty_like(x), np.empty_like(x)
    u = np.empty((T, n_agents, dyn.m))
    attacked = np.zeros((T, n_agents), dtype=bool)
    sent, dropped = np.zeros(T, dtype=int), np.zeros(T, dtype=int)
    for k in range(T):
        packets = {c.id: c.sense() for c in cores}
        decision = attack.decide(k)
        lost = set(decision.dropped_edges)
        records = []
        for c in cores:
            delivered = {j: packets[j] for j, _ in c.neighbours if (j, c.id) not in lost}
            records.append(c.act(delivered))
        for c in cores:
            c.advance()
        for r in records:
            x[k, r.agent], z[k, r.agent], x_hat[k, r.agent], u[k, r.agent] = r.x, r.z, r.x_hat, r.u
        attacked[k, list(decision.attacked)] = True
        sent[k] = len(scenario.edges)
        dropped[k] = len(decision.dropped_edges)
        if on_step is not None:
            on_step(k, packets, decision, records)
    return Trajectory(x, z, x_hat, u, attacked, sent, dropped)


def record_run(scenario: Scenario, path: str | Path, *, run_id: str = "sim") -> Trajectory:
    """Run once and write the runtime's MCAP channels (network/mcap_log) to `path`."""
    from network import codec, names
    from network.mcap_log import McapLog

    dt_ns = round(scenario.run.dt * 1e9)
    info = {
        "run_id": run_id,
        "source": "simulate",
        "seed": scenario.run.seed,
        "steps": scenario.run.steps,
        "scenario_path": scenario.path,
    }
    with McapLog(path, scenario_text=scenario.text, run_info=info) as log:
        seq = [0]

        def write(key: str, obj: dict, k: int) -> None:
            log.write(key, codec.encode(obj), k * dt_ns + seq[0])
            seq[0] += 1

        def on_step(k, packets, decision, records):
            seq[0] = 0
            lost = set(decision.dropped_edges)
            for i, p in packets.items():
                write(names.packet(run_id, i), codec.packet_msg(p), k)
            delivered_total = 0
            for c in scenario.agents[1:]:
                senders = [j for j, _ in scenario.in_neighbours(c.id)]
                got = [j for j in senders if (j, c.id) not in lost]
                delivered_total += len(got)
                write(
                    names.inbox(run_id, c.id),
                    {
                        "step": k,
                        "receiver": c.id,
                        "packets": [codec.packet_msg(packets[j]) for j in got],
                        "dropped": [j for j in senders if (j, c.id) in lost],
                    },
                    k,
                )
            write(
                names.proxy_step(run_id),
                codec.step_msg(
                    decision,
                    len(scenario.edges),
                    delivered_total,
                    link=scenario.attack.scope == "link",
                ),
                k,
            )
            for r in records:
                write(names.state(run_id, r.agent), codec.state_msg(r), k)

        return run_once(scenario, on_step=on_step)
