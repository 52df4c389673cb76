"""One common gain G for all followers that makes A_x of Theorem 1 Schur.

With G_i = G for every follower, A_x = I (x) A - (L + diag(b)) (x) B_bar G, whose eigenvalues are
those of A - lambda_j B_bar G over the eigenvalues lambda_j of L + diag(b) (complex ones too).
The design:

1. an LQR-type gain K = (R_u + B_bar^T P B_bar)^-1 B_bar^T P A, P from the discrete Riccati
   equation of (A, B_bar, Q_w, R_u), for a few weightings Q_w = q I (small q: the low-gain
   design of You & Xie, which has the widest gain margin);
2. a scale c from a 1-D search minimising max_j rho(A - c lambda_j B_bar K);
3. a short Nelder-Mead polish of G itself on the same min-max radius;
4. always a verification on the full A_x built block by block (agents/theory.py).

For one input and a real spectrum of L + diag(b) a common gain exists iff (You & Xie 2011)

    prod_{|mu| >= 1} |mu(A)|  <  (lambda_max + lambda_min) / (lambda_max - lambda_min),

and applying it to A / r gives the smallest radius any common gain can reach (`radius_bound`).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize
import tomlkit

from testudo.agents.theory import (
    SCHUR_MARGIN,
    closed_loop_matrix,
    interaction_matrix,
    spectral_radius,
)
from testudo.agents.transform import DelayFreeTransform
from testudo.model.scenario import Scenario, parse_scenario

STATE_WEIGHTS = (1e-6, 1e-4, 1e-2, 1.0, 1e2)


@dataclasses.dataclass(frozen=True, eq=False)
class Design:
    """A common gain (one copy per follower) and how well it does."""

    gains: tuple[np.ndarray, ...]
    rho_closed_loop: float  # verified on the full A_x
    consensusable: bool
    scale: float  # c in G = c K (before the polish)
    state_weight: float  # q of the winning Riccati weighting Q_w = q I
    lqr_gain: np.ndarray  # K of the winning weighting
    eig_interaction: np.ndarray
    mahler_measure: float  # prod of |mu(A)| over |mu| >= 1
    spread_bound: float | None  # (l_max + l_min) / (l_max - l_min), real spectrum only
    radius_bound: float | None  # best radius any common gain reaches (m = 1, real spectrum)
    reason: str

    def to_json(self) -> dict[str, Any]:
        """The design as JSON (`testudo design --json`)."""
        return {
            "gains": [G.tolist() for G in self.gains],
            "rho_closed_loop": self.rho_closed_loop,
            "consensusable": self.consensusable,
            "scale": self.scale,
            "state_weight": self.state_weight,
            "lqr_gain": self.lqr_gain.tolist(),
            "eig_interaction": [[float(z.real), float(z.imag)] for z in self.eig_interaction],
            "mahler_measure": self.mahler_measure,
            "spread_bound": self.spread_bound,
            "radius_bound": self.radius_bound,
            "reason": self.reason,
        }


def mahler_measure(A: np.ndarray, r: float = 1.0) -> float:
    """prod over the eigenvalues mu of A with |mu| >= r of |mu| / r."""
    mags = np.abs(np.linalg.eigvals(A)) / r
    return float(np.prod(mags[mags >= 1.0]))


def spread_bound(lams: np.ndarray) -> float | None:
    """(l_max + l_min) / (l_max - l_min) for a real positive spectrum; None when complex."""
    if np.any(np.abs(lams.imag) > 1e-9):
        return None
    lo, hi = float(lams.real.min()), float(lams.real.max())
    return math.inf if hi - lo < 1e-12 else (hi + lo) / (hi - lo)


def radius_bound(A: np.ndarray, lams: np.ndarray, m: int) -> float | None:
    """Smallest r with mahler_measure(A, r) < spread: You & Xie's condition for A / r (m = 1)."""
    spread = spread_bound(lams)
    if spread is None or m != 1:
        return None
    if math.isinf(spread):
        return 0.0
    # mahler_measure(A, r) falls continuously from +inf (r -> 0) to 1 (r >= max |mu|).
    hi = max(float(np.abs(np.linalg.eigvals(A)).max()), 1e-12)
    return float(scipy.optimize.brentq(lambda r: mahler_measure(A, r) - spread, 1e-9 * hi, hi))


def _lqr_gain(A: np.ndarray, B: np.ndarray, q: float) -> np.ndarray | None:
    n, m = B.shape
    try:
        P = scipy.linalg.solve_discrete_are(A, B, q * np.eye(n), np.eye(m))
    except (np.linalg.LinAlgError, ValueError):
        return None  # (A, B_bar) not stabilisable
    return np.linalg.solve(np.eye(m) + B.T @ P @ B, B.T @ P @ A)


def _worst_radius(A: np.ndarray, BG: np.ndarray, lams: np.ndarray) -> float:
    return max(spectral_radius(A - lam * BG) for lam in lams)


def _best_scale(A: np.ndarray, BK: np.ndarray, lams: np.ndarray) -> tuple[float, float]:
    f = lambda c: _worst_radius(A, c * BK, lams)  # noqa: E731
    grid = np.logspace(-3, 3, 361)
    vals = [f(c) for c in grid]
    i = int(np.argmin(vals))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = scipy.optimize.minimize_scalar(f, bounds=(lo, hi), method="bounded")
    return (float(res.x), float(res.fun)) if res.fun < vals[i] else (float(grid[i]), vals[i])


def design_common_gain(scenario: Scenario) -> Design:
    """Search a common G (steps 1-4 above) for `scenario`'s dynamics and topology."""
    dyn = scenario.dynamics
    A = np.array(dyn.A)
    B_bar = DelayFreeTransform(dyn).B_bar
    H = interaction_matrix(scenario)
    all_lams = np.linalg.eigvals(H)
    lams = np.unique(np.round(all_lams, 10))
    n, m = dyn.n, dyn.m

    best: tuple[float, float, float, np.ndarray] | None = None  # (rho, c, q, K)
    for q in STATE_WEIGHTS:
        K = _lqr_gain(A, B_bar, q)
        if K is None:
            continue
        c, rho = _best_scale(A, B_bar @ K, lams)
        if best is None or rho < best[0]:
            best = (rho, c, q, K)
    mahler = mahler_measure(A)
    spread = spread_bound(all_lams)
    r_bound = radius_bound(A, all_lams, m)
    if best is None:
        zero = np.zeros((m, n))
        return Design(
            tuple(zero for _ in scenario.agents[1:]),
            spectral_radius(A),
            False,
            0.0,
            math.nan,
            zero,
            all_lams,
            mahler,
            spread,
            r_bound,
            "no common gain found: (A, B_bar) is not stabilisable (the Riccati equation "
            "has no stabilising solution)",
        )
    _, c, q, K = best
    G = c * K
    # Polish G itself: the LQR family need not hold the min-max optimum.
    res = scipy.optimize.minimize(
        lambda g: _worst_radius(A, B_bar @ g.reshape(m, n), lams),
        G.ravel(),
        method="Nelder-Mead",
        options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 400 * m * n},
    )
    if res.fun < best[0]:
        G = res.x.reshape(m, n)
    gains = tuple(G.copy() for _ in scenario.agents[1:])
    rho = spectral_radius(
        closed_loop_matrix(A, B_bar, list(gains), scenario.adjacency, scenario.leader_weights)
    )
    ok = rho < 1 - SCHUR_MARGIN
    if ok:
        reason = f"common gain found: rho(A_x) = {rho:.6g}"
        if r_bound is not None:
            reason += f" (no common gain can go below {r_bound:.6g})"
    else:
        reason = (
            f"no common gain found: the best radius reached is rho(A_x) = {rho:.6g} >= 1; "
            f"unstable modes' product prod|mu(A)| = {mahler:.6g}"
        )
        if spread is not None:
            verdict = "exceeds" if mahler >= spread else "is below"
            reason += (
                f" {verdict} the spread bound (l_max + l_min)/(l_max - l_min) = {spread:.6g} of "
                "L + diag(b)"
            )
            if m == 1 and mahler >= spread:
                reason += ": the system is not consensusable with one gain (You & Xie)"
        else:
            reason += (
                " (L + diag(b) has complex eigenvalues: the real-spectrum bound does not apply)"
            )
    return Design(gains, rho, ok, c, q, K, all_lams, mahler, spread, r_bound, reason)


# ---------------------------------------------------------------------------------------------
# Writing a designed copy of a scenario file.


def designed_text(
    scenario: Scenario,
    gains: list[np.ndarray],
    *,
    name: str,
    note: str,
    description: str | None = None,
) -> str:
    """The scenario's text with the follower `gain` values replaced, comments kept (tomlkit).

    The top-level `name` (and `description`, when given) are set and a header comment with
    `note` is prepended; every other line of the source stays as it was.
    """
    doc = tomlkit.parse(scenario.text)
    followers = doc.get("followers", [])
    if len(followers) != len(gains):
        raise ValueError(f"found {len(followers)} [[followers]] tables, expected {len(gains)}")
    doc["name"] = name
    if description is not None:
        doc["description"] = description
    for table, G in zip(followers, gains, strict=True):
        table["gain"] = tomlkit.array([[float(v) for v in row] for row in np.asarray(G)])
        table["gain"].comment("designed")
    header = "".join(f"# {t}\n" for t in note.splitlines())
    return header + tomlkit.dumps(doc)


def write_designed(scenario: Scenario, gains: list[np.ndarray], out_path: str | Path) -> Scenario:
    """Write `scenario` with `gains` to `out_path` and return the reloaded, checked copy."""
    out = Path(out_path)
    A = np.array(scenario.dynamics.A)
    B_bar = DelayFreeTransform(scenario.dynamics).B_bar
    rounded = [np.array([[float(format(v, ".8g")) for v in r] for r in G]) for G in gains]
    rho = spectral_radius(
        closed_loop_matrix(A, B_bar, rounded, scenario.adjacency, scenario.leader_weights)
    )
    note = (
        f"Generated by `testudo design` from {scenario.path} ({scenario.name}):\n"
        f"one common gain for every follower, rho(A_x) = {rho:.6g} (Theorem 1 needs < 1).\n"
        "Everything below is the source file, comments included, except the follower gains\n"
        "(marked `# designed`), name and description: the source's remarks on its gains do\n"
        "not apply to this file."
    )
    old = tomllib.loads(scenario.text).get("description")
    desc = f"{old}; common gain by testudo design, rho(A_x) = {rho:.4g}" if old else None
    text = designed_text(scenario, rounded, name=out.stem, note=note, description=desc)
    tomllib.loads(text)  # a malformed rewrite fails here, before anything is written
    reloaded = parse_scenario(text, str(out))
    for want, agent in zip(rounded, reloaded.agents[1:], strict=True):
        assert np.array_equal(agent.gain, want), "gain round trip through TOML"
    out.write_text(text, encoding="utf-8")
    return reloaded
