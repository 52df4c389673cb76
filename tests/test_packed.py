"""agents/packed.py: a packed process's agents stepped together (sense, act's state records,
advance) give AgentCore's numbers bit for bit (compared as the encoded messages, so that even
the sign of a zero counts)."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from strategies import Space, scenarios

from testudo.agents.core import AgentCore
from testudo.agents.delivery import Links, Transit
from testudo.agents.dos import AttackModel
from testudo.agents.packed import PackedCores
from testudo.frontend.bench.fleet import write_fleet
from testudo.model.errors import ScenarioError
from testudo.model.messages import encode
from testudo.model.scenario import Scenario, load_scenario, shipped_dir


def _step_of(p) -> int:
    return p.step


def closed_loop(sc: Scenario, groups: list[list[int]] | None, *, restart: int | None = None):
    """agents.simulate.run_once's loop, every packet and state record encoded; with `groups`
    (in id order) each group's sense, act and advance go through one PackedCores. `restart`:
    that follower rejoins from its record of 3 steps before the middle step (restore)."""
    cores = [AgentCore(sc, i) for i in sc.agent_ids]
    packs = [PackedCores([cores[i] for i in g]) for g in groups] if groups else None
    attack, transit = AttackModel(sc), Transit(Links.of(sc))
    out, kept, mid = [], {}, sc.run.steps // 2
    for k in range(sc.run.steps):
        if restart is not None and k == mid:
            cores[restart].restore(kept[mid - 3], k)
        if packs is None:
            packets = {c.id: c.sense() for c in cores}
        else:
            packets = {p.sender: p for pack in packs for p in pack.sense()}
        decision = attack.decide(k)
        boxes = tuple(transit.inbox(c.id, packets, decision, _step_of) for c in cores[1:])
        if packs is None:
            records = [cores[0].act()]
            records += [c.act(b.delivered) for c, b in zip(cores[1:], boxes, strict=True)]
        else:
            got = [None] + [(b.delivered, ()) for b in boxes]
            records = [r for pack in packs for r in pack.act([got[c.id] for c in pack.cores])]
        if packs is None:
            for c in cores:
                c.advance()
        else:
            for pack in packs:
                pack.advance()
        if restart is not None:
            kept[k] = records[restart]
        out.append([encode(packets[i]) for i in sorted(packets)] + [encode(r) for r in records])
    return out


@pytest.mark.slow
def test_a_fleet_packed_in_two_processes_gives_the_per_agent_numbers_bit_for_bit(tmp_path):
    sc = load_scenario(write_fleet(40, tmp_path / "fleet.toml", steps=160))
    ids = sc.agent_ids
    groups = [list(ids[:21]), list(ids[21:])]
    assert all(PackedCores([AgentCore(sc, i) for i in g]).packed for g in groups)
    want = closed_loop(sc, None)
    assert closed_loop(sc, groups) == want
    assert closed_loop(sc, [list(ids)]) == want


@pytest.mark.parametrize("name", ["formation-wedge", "wedge-hostile-network", "paper-example-2"])
def test_shipped_scenarios_packed_equal_the_per_agent_core(name):
    sc = load_scenario(shipped_dir() / f"{name}.toml").with_overrides(steps=120)
    ids = list(sc.agent_ids)
    assert closed_loop(sc, [ids[:3], ids[3:]]) == closed_loop(sc, None)


def test_a_restarted_agent_steps_alone_until_its_filter_rejoins_the_others(tmp_path):
    """After AgentCore.restore its P is P0's own array: the pack steps one by one, then, once
    a covariance step has made the P the shared one again, together; the numbers are the
    per-agent core's throughout."""
    sc = load_scenario(write_fleet(12, Path(tmp_path) / "fleet.toml", steps=80))
    ids = list(sc.agent_ids)
    want = closed_loop(sc, None, restart=5)
    assert closed_loop(sc, [ids[:7], ids[7:]], restart=5) == want
    assert want != closed_loop(sc, None)  # the restart did change the run


def test_dimension_one_and_the_leader_frame_step_through_the_per_agent_core(tmp_path):
    sc = load_scenario(shipped_dir() / "paper-example-1.toml")
    cores = [AgentCore(sc, i) for i in sc.agent_ids]
    if min(sc.dynamics.n, sc.dynamics.m, sc.dynamics.l) < 2:
        assert not PackedCores(cores).packed
    assert not PackedCores(cores[:1]).packed  # a batch of one is the core itself


@pytest.mark.slow
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios(Space(max_followers=5, attacks=True)))
def test_generated_scenarios_packed_equal_the_per_agent_core(sc):
    sc = sc.with_overrides(steps=min(sc.run.steps, 40))
    ids = list(sc.agent_ids)
    groups = [ids[: len(ids) // 2 + 1], ids[len(ids) // 2 + 1 :]]
    try:
        want = closed_loop(sc, None)
    except ScenarioError:  # a valid file the cores refuse (a detector without a steady state)
        assume(False)
    assert closed_loop(sc, [g for g in groups if g]) == want
