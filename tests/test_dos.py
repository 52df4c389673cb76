"""The DoS process: burst bound, effective rate, windows, periodic attacks, links, commands."""

from __future__ import annotations

import numpy as np
import pytest

from testudo.agents.dos import AttackModel, effective_attack_rate
from testudo.model.errors import CommandError, MessageError
from testudo.model.messages import AttackCommand, Enable, SetAttack, SetMode, StopAll, decode
from testudo.model.scenario import load_scenario, parse_scenario, shipped_dir

BASE = (
    "[dynamics]\nA = [[1.0]]\nB = [[1.0]]\nC = [[1.0]]\nQ = [[0.01]]\nR = [[0.01]]\n"
    "[leader]\nx0 = [0.0]\n"
    "[[followers]]\nx0 = [1.0]\ngain = [[0.5]]\n"
    "[[followers]]\nx0 = [1.0]\ngain = [[0.5]]\n"
    "[[followers]]\nx0 = [1.0]\ngain = [[0.5]]\n"
    "[topology]\nedges = [[0, 1], [1, 2], [0, 2], [2, 3]]\n"
)


def _scenario(attack: str, seed: int = 3):
    return parse_scenario(BASE + f"[run]\nseed = {seed}\n" + attack, "t.toml")


def _raster(model: AttackModel, steps: int) -> np.ndarray:
    out = np.zeros((steps, len(model.followers) + 1), dtype=bool)
    for k in range(steps):
        out[k, list(model.decide(k).attacked)] = True
    return out


def _longest_run(col: np.ndarray) -> int:
    best = cur = 0
    for a in col:
        cur = cur + 1 if a else 0
        best = max(best, cur)
    return best


@pytest.mark.parametrize(("alpha", "d"), [(0.6, 2), (0.3, 4), (0.9, 1), (0.5, 8)])
def test_burst_bound_holds_and_the_rate_matches_the_markov_chain(alpha: float, d: int) -> None:
    steps = 40_000
    raster = _raster(
        AttackModel(_scenario(f"[attack]\nprobability = {alpha}\nmax_burst = {d}\n")), steps
    )
    rate = effective_attack_rate(alpha, d)
    for r in (1, 2, 3):
        assert _longest_run(raster[:, r]) <= d
        # The attack indicator is a Markov chain: allow 5 standard errors with a generous
        # correlation allowance (runs of up to d + 1 steps).
        se = np.sqrt(rate * (1 - rate) / steps * (d + 1))
        assert abs(raster[:, r].mean() - rate) < 5 * se
    assert not raster[:, 0].any()  # the leader receives nothing


def test_effective_rate_closed_form() -> None:
    assert effective_attack_rate(0.6, 2) == pytest.approx((0.6 + 0.36) / (1 + 0.6 + 0.36))
    assert effective_attack_rate(0.5, 0) == 0.0
    assert effective_attack_rate(0.0, 5) == 0.0


def test_windows_give_exactly_their_steps_and_periodic_attacks_repeat() -> None:
    sc = _scenario(
        "[attack]\nprobability = 0.0\nwindows = [{ agents = [3], start = 5, stop = 12 }]\n"
        "periodic = [{ agents = [1], period = 10, length = 3, phase = 2 }]\n"
    )
    raster = _raster(AttackModel(sc), 40)
    assert np.flatnonzero(raster[:, 3]).tolist() == list(range(5, 12))
    assert np.flatnonzero(raster[:, 1]).tolist() == [2, 3, 4, 12, 13, 14, 22, 23, 24, 32, 33, 34]
    assert not raster[:, 2].any()


def test_targets_limit_the_bernoulli_attack() -> None:
    raster = _raster(
        AttackModel(_scenario("[attack]\nprobability = 0.9\nmax_burst = 3\ntargets = [2]\n")), 500
    )
    assert raster[:, 2].any() and not raster[:, 1].any() and not raster[:, 3].any()


def test_link_scope_drops_edges_independently() -> None:
    model = AttackModel(_scenario('[attack]\nprobability = 0.5\nmax_burst = 2\nscope = "link"\n'))
    partial = 0
    for k in range(2000):
        dec = model.decide(k)
        lost_into_2 = {s for s, r in dec.dropped_edges if r == 2}
        partial += len(lost_into_2) == 1  # one of 2's two in-links dropped, not the other
        assert set(dec.attacked) == {r for _, r in dec.dropped_edges}
    assert partial > 500


def test_live_commands_apply_and_never_shift_the_random_streams() -> None:
    sc = _scenario("[attack]\nprobability = 0.4\nmax_burst = 2\n")
    plain, toggled = AttackModel(sc), AttackModel(sc)
    a = _raster(plain, 100)
    b = np.zeros_like(a)
    for k in range(100):
        if k == 30:
            toggled.apply(SetMode(3, "force"))
        if k == 50:
            toggled.apply(SetMode(3, "auto"))
        b[k, list(toggled.decide(k).attacked)] = True
    assert b[30:50, 3].all()
    assert np.array_equal(a[:30], b[:30])
    # After the release only the burst counter differs, and it re-synchronises at the first
    # common miss; had a stream shifted, the rasters would differ for good.
    assert np.array_equal(a[60:], b[60:])
    assert np.array_equal(a[:, 1:3], b[:, 1:3])
    assert toggled.apply(StopAll()) == StopAll()
    assert not any(toggled.decide(k).attacked for k in range(100, 200))


@pytest.mark.parametrize(
    ("command", "error", "match"),
    [
        (b'{"op":"agent","agent":0,"mode":"force"}', CommandError, "0 is not a follower"),
        (b'{"op":"agent","agent":2,"mode":"loud"}', MessageError, "Invalid enum value 'loud'"),
        (b'{"op":"set","probability":1.5}', CommandError, r"1.5 is not in \[0, 1\]"),
        (b'{"op":"set","max_burst":-1}', CommandError, "-1 is not a whole number"),
        (b'{"op":"explode"}', MessageError, "Invalid value 'explode' - at `\\$.op`"),
    ],
)
def test_bad_commands_are_refused_with_a_reason(command, error, match) -> None:
    model = AttackModel(_scenario("[attack]\nprobability = 0.4\n"))
    with pytest.raises(error, match=match):
        model.apply(decode(command, AttackCommand))


def test_paper_example_2_straggler_window(scenario_dir) -> None:
    sc = load_scenario(scenario_dir / "paper-example-2.toml")
    raster = _raster(AttackModel(sc), 100)
    assert raster[20:60, 3].all()


@pytest.mark.parametrize("name", ["formation-wedge", "paper-example-1", "paper-example-1-designed"])
def test_the_plain_bernoulli_decision_is_the_general_one_under_live_commands(name):
    """AttackModel.decide's Python path for the Bernoulli DoS alone against step()'s arrays:
    the same decisions, parts and burst counters, step by step, with commands in between."""
    sc = load_scenario(shipped_dir() / f"{name}.toml").with_overrides(steps=400)
    fast, slow = AttackModel(sc), AttackModel(sc)
    slow.plain = False
    assert fast.plain
    rng = np.random.default_rng(11)
    followers, attacked = list(fast.followers), 0
    for k in range(400):
        if rng.random() < 0.05:
            pick = rng.integers(4)
            cmd = (SetMode(int(rng.choice(followers)), str(rng.choice(["auto", "force", "off"]))),
                   SetAttack(probability=float(rng.random()), max_burst=int(rng.integers(0, 4))),
                   StopAll(), Enable())[pick]  # fmt: skip
            fast.apply(cmd)
            slow.apply(cmd)
        a, b = fast.decide(k), slow.decide(k)
        assert (a.step, a.attacked, a.dropped_edges, a.tau, a.hits, a.deception) == (
            b.step, b.attacked, b.dropped_edges, b.tau, b.hits, b.deception)  # fmt: skip
        assert a.drop.dtype == b.drop.dtype and a.drop.tobytes() == b.drop.tobytes()
        assert [n for n, _ in a.parts] == [n for n, _ in b.parts]
        assert all(
            x.tobytes() == y.tobytes() for (_, x), (_, y) in zip(a.parts, b.parts, strict=True)
        )
        assert fast.burst.tobytes() == slow.burst.tobytes()
        attacked += bool(a.attacked)
    assert attacked >= 40  # the comparison saw attacks, not only quiet steps


def test_a_model_with_windows_or_fault_models_takes_the_general_path():
    for name in ("wedge-hostile-network", "paper-example-2"):  # fault models; a window
        assert not AttackModel(load_scenario(shipped_dir() / f"{name}.toml")).plain
