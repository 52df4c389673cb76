"""The batched Monte Carlo engine: the whole closed loop of agents/core.py, vectorised over
R runs and all agents at once with numpy.

Per step k, for every run and agent, exactly what :class:`testudo.agents.core.AgentCore` does,
in the paper's order, with the attack and the delivery rule of the other drivers:

1. y(k) = C x(k-h2) + v(k) for k >= h2 (1); y~(k) by (4); Kalman update (6) -> x^(k|k);
2. the DoS of step k: :class:`testudo.agents.dos.AttackProcess` over all runs at once, and
   each edge's fate by :func:`testudo.agents.delivery.fates`;
3. the predictor (7)-(8) for every edge: a delivered packet replaces the receiver's copy of
   x^_j, an undelivered one is propagated one step ("predict": A x + B_bar u_0, "hold":
   A x + B_bar u_j(last packet), "none": kept); senders never heard from are left out of (9);
4. u_i(k) by (9) with offsets and the leader input as feed-forward (u_0 for the leader);
5. Kalman predict with B_bar u(k); x(k+1) = A x(k) + B u(k-h1) + w(k) (1).

In the leader frame (``frame="leader"``) every quantity is taken relative to the leader's true
state: x_i - x_0, z_i - z_0, x^_i - z_0, u_i - u_0 (u_0 from step 0 on). For these linear
agents that is exact: the differences in (9), the filter's innovations (6) and the predictor
(7) do not see a common shift, and the leader's own noise enters every agent as a common
disturbance (-w_0(k) in the plant and the filter's predict, -C_bar sum_p A^p w_0(k-1-p) in the
innovation of (4), the leader's step z_0(k) - A z_0(k-1) in the predictor's). The numbers stay
at the size of the floor, however far an unstable leader goes; in absolute coordinates they
carry the rounding of |x_0(k)| (agents/precision.py). The consensus error is the same in both.

The covariance recursion of (6) is the same for every agent and run (same P0, same update
schedule), so P(k|k-1), K(k) and P(k|k) are computed once per step, not per run.

Random numbers come from a :class:`Draws`. :func:`reference_draws` reads the very streams the
per-agent reference uses (testudo.agents.noise: one generator per (seed, run, agent), l normals
for v(k) then n for w(k) per step; one uniform per attack chain and step), so that by default
run r of the engine equals ``agents.simulate.run_once(scenario, run=r)`` to rounding.
:func:`fast_draws` uses one generator per chunk of runs instead: statistically the same,
not the reference's numbers.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np

from testudo.agents.delivery import DELIVERED, DelayLine, Links, fates
from testudo.agents.dos import (
    AttackProcess,
    attack_chains,
    chain_rng,
    model_streams,
    model_units,
    model_widths,
)
from testudo.agents.measures import consensus_error
from testudo.agents.noise import Stream, noise_rng, sqrt_factor, stream
from testudo.agents.transform import DelayFreeTransform
from testudo.model.errors import ScenarioError
from testudo.model.scenario import Scenario


def users_code(scenario: Scenario) -> bool:
    """The scenario runs a user's code: its own [protocol] controller or a plug-in attacker
    (those run on the per-agent loop, in absolute coordinates, which drivers then pick)."""
    return scenario.controller is not None or bool(scenario.attack.plugin)


def batchable(scenario: Scenario) -> bool:
    """The batched engine covers `scenario`: no deception attacks and no detector (those run
    per agent, by testudo.agents.simulate, which `simulate` then picks)."""
    return not scenario.attack.deceptions and scenario.detector.kind == "none"


# Runs are simulated in chunks whose draws fit in about this many bytes.
_CHUNK_BYTES = 64 * 2**20

Progress = Callable[[int, int], None]  # (agent-steps done, agent-steps total)
Frame = Literal["absolute", "leader"]
FRAMES: tuple[str, ...] = ("absolute", "leader")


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
        return self.normals.shape[0]

    def take(self, lo: int, hi: int) -> Draws:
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


def chunk_runs(scenario: Scenario) -> int:
    """How many runs :func:`simulate_batch` simulates at once: their draws fit in about
    _CHUNK_BYTES. Fast draws come from one generator per such chunk.

    A chunk of one run can differ from the same run in a wider chunk in the last bit in the
    leader frame (numpy multiplies a one-row matrix by another BLAS routine), so a split of the
    runs (testudo.api.simulate) cuts inside these chunks and leaves no piece of one run.
    """
    dyn, T, n_agents = scenario.dynamics, scenario.run.steps, len(scenario.agents)
    per_model = sum(len(model_units(scenario, m)) * w for m, w in
                    zip(scenario.attack.models, model_widths(scenario), strict=True))  # fmt: skip
    per_run = T * (n_agents * (dyn.l + dyn.n) + len(attack_chains(scenario)) + per_model) * 8
    return max(1, _CHUNK_BYTES // per_run)


@dataclasses.dataclass(frozen=True, eq=False)
class BatchResult:
    """R runs of one scenario.

    Attributes:
        ms: [run, step] mean over followers of ||z_i(k) - z_0(k) - f_i||^2 (Definition 1).
        attack_share: [run] share of (step, follower) pairs attacked.
        dropped: [run, step] number of directed edges whose packet was lost.
        x, z, x_hat, u: [run, step, agent, component], only with ``trajectories=True``.
        attacked: [run, step, agent] bool, only with ``trajectories=True``.
        frame: "absolute" or "leader" (then x, z, x_hat are relative to z_0 and u to u_0).
    """

    ms: np.ndarray
    attack_share: np.ndarray
    dropped: np.ndarray
    x: np.ndarray | None = None
    z: np.ndarray | None = None
    x_hat: np.ndarray | None = None
    u: np.ndarray | None = None
    attacked: np.ndarray | None = None
    frame: Frame = "absolute"


def simulate_batch(
    scenario: Scenario,
    runs: int,
    *,
    first_run: int = 0,
    draws: Draws | Literal["reference", "fast"] = "reference",
    trajectories: bool = False,
    on_progress: Progress | None = None,
    frame: Frame = "absolute",
) -> BatchResult:
    """Runs first_run .. first_run + runs - 1 of `scenario` (its steps, seed, compensation).

    Args:
        scenario: the validated scenario.
        runs: how many Monte Carlo runs.
        first_run: the Monte Carlo index of the first run (selects the reference streams).
        draws: explicit :class:`Draws` for exactly `runs` runs, or "reference" (the streams of
            agents/noise.py, the default) or "fast" (:func:`fast_draws`), generated per chunk.
        trajectories: also return x, z, x^, u and the attacked flags of every run and step.
        on_progress: called now and then with (agent-steps done, agent-steps total).
        frame: "absolute" (the agents' own coordinates, bit for bit the reference) or
            "leader" (relative to the leader's true state: exact, and free of the float64
            horizon of an unstable A).
    """
    if frame not in FRAMES:
        raise ValueError(f"frame: {frame!r} is not one of {', '.join(FRAMES)}")
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    if not batchable(scenario):
        raise ScenarioError(
            f"{scenario.path}: attack.inject/replay, protocol.detector: the batched engine has "
            "neither deception attacks nor the detector; the reference engine has"
        )
    if scenario.attack.plugin:
        raise ScenarioError(
            f"{scenario.path}: attack.plugin: the batched engine runs only the built-in attack "
            "models; the reference engine hosts plug-in attackers"
        )
    dyn, T, n_agents = scenario.dynamics, scenario.run.steps, len(scenario.agents)
    if isinstance(draws, Draws):
        want_n = (runs, n_agents, T, dyn.l + dyn.n)
        want_u = (runs, len(attack_chains(scenario)), T)
        if draws.normals.shape != want_n or draws.uniforms.shape != want_u:
            raise ValueError(
                f"draws: expected normals {want_n} and uniforms {want_u}, got "
                f"{draws.normals.shape} and {draws.uniforms.shape}"
            )
    elif draws not in ("reference", "fast"):
        raise ValueError(f"draws: {draws!r} is not 'reference', 'fast' or a Draws")
    chunk = min(runs, chunk_runs(scenario))
    engine = _Engine(scenario, leader_frame=frame == "leader")
    total, done = runs * T * n_agents, [0]

    def tick(steps: int, width: int) -> None:
        done[0] += steps * width * n_agents
        if on_progress is not None:
            on_progress(done[0], total)

    parts = []
    for lo in range(0, runs, chunk):
        hi = min(runs, lo + chunk)
        if isinstance(draws, Draws):
            part = draws.take(lo, hi)
        else:
            make = reference_draws if draws == "reference" else fast_draws
            part = make(scenario, range(first_run + lo, first_run + hi))
        parts.append(engine.run(part, trajectories, lambda s, w=hi - lo: tick(s, w)))
    if len(parts) == 1:
        return parts[0]
    fields = {}
    for f in dataclasses.fields(BatchResult):
        vals = [getattr(p, f.name) for p in parts]
        fields[f.name] = vals[0] if vals[0] is None or f.name == "frame" else np.concatenate(vals)
    return BatchResult(**fields)


class _Engine:
    """The scenario's constant matrices and index arrays, shared by every chunk."""

    def __init__(self, sc: Scenario, *, leader_frame: bool = False) -> None:
        dyn = sc.dynamics
        self.lead = leader_frame
        tf = DelayFreeTransform(dyn)
        self.sc, self.dyn, self.T = sc, dyn, sc.run.steps
        self.h1, self.h2, self.h = dyn.h1, dyn.h2, tf.h
        self.A, self.B, self.C = np.array(dyn.A), np.array(dyn.B), np.array(dyn.C)
        self.Bb, self.Cb = tf.B_bar, tf.C_bar
        self.AB = [np.linalg.matrix_power(self.A, p) @ self.Bb for p in range(max(self.h, 1))]
        self.Fq, self.Fr = sqrt_factor(dyn.Q), sqrt_factor(dyn.R)
        self.u0 = np.array(sc.leader_input)
        n_agents = len(sc.agents)
        self.x0 = np.array([a.x0 for a in sc.agents])
        if leader_frame:
            self.x0 = self.x0 - self.x0[0]
        self.f = np.array([a.offset for a in sc.agents])
        self.Gt = np.array([np.array(a.gain).T for a in sc.agents[1:]])  # [follower, n, m]
        # Edges in Links order (receiver, then sender): the link chains index them.
        self.links = links = Links.of(sc)
        self.snd, self.rcv, self.wgt = links.sender, links.receiver, links.weight
        # Edge terms of each follower, as a padded table of edge indices; the pad points at an
        # extra all-zero slot. Summing its columns in order adds the terms sender by sender,
        # as agents/protocol.py does (and no 0 * inf from a matrix product in diverged runs).
        per = [list(range(links.into(r).start, links.into(r).stop)) for r in range(1, n_agents)]
        width = max(len(p) for p in per)
        self.table = np.array([p + [len(links)] * (width - len(p)) for p in per]).T
        same = all(np.array_equal(a.gain, sc.agents[1].gain) for a in sc.agents[1:])
        self.G_common = np.array(sc.agents[1].gain).T if same else None  # [n, m]

    def run(self, draws: Draws, keep: bool, tick: Callable[[int], None]) -> BatchResult:
        dyn, T, sc = self.dyn, self.T, self.sc
        n, m, l = dyn.n, dyn.m, dyn.l
        R, n_agents = draws.runs, len(sc.agents)
        E, F = len(self.snd), n_agents - 1
        A_T, B_T, C_T, Bb_T, Cb_T = self.A.T, self.B.T, self.C.T, self.Bb.T, self.Cb.T
        ABt = [M.T for M in self.AB]
        mode = sc.compensation
        drive_u0 = self.Bb @ self.u0  # B_bar u_0, as NeighbourPredictor computes it
        I_n = np.eye(n)
        snd = self.snd
        attack = AttackProcess(sc, runs=R)

        # Step-major noise: [step, run, agent, .] and [step, run, chain].
        V = np.ascontiguousarray(np.moveaxis(_mm(draws.normals[..., :l], self.Fr.T), 2, 0))
        W = np.ascontiguousarray(np.moveaxis(_mm(draws.normals[..., l:], self.Fq.T), 2, 0))
        U = np.ascontiguousarray(np.moveaxis(draws.uniforms, 2, 0))
        MU = [np.ascontiguousarray(np.moveaxis(a, 2, 0)) for a in draws.models]  # [step, ...]
        late = DelayLine(self.sc.attack.max_delay, R, E, n, m) if attack.has_delay else None

        x = np.ascontiguousarray(np.broadcast_to(self.x0, (R, n_agents, n)), dtype=float)
        x_hist: deque[np.ndarray] = deque([x], maxlen=self.h2 + 1)  # x(k), ..., x(k-h2)
        zero_u = np.zeros((R, n_agents, m))
        u_hist: deque[np.ndarray] = deque([zero_u] * max(self.h, 1), maxlen=max(self.h, 1))
        x_hat = x.copy()  # z(0) = x(0) (5)
        P = np.array(dyn.P0)  # P(0|-1), as agents/observer.py
        est = np.zeros((R, E, n))  # the receiver's copy of x^_sender, per edge
        last_u = np.zeros((R, E, m))
        heard = np.zeros((R, E), dtype=bool)
        terms = np.zeros((R, E + 1, n))  # slot E stays zero: the pad of self.table
        lead = self.lead
        if lead:
            # The leader's true z_0(k), its last step and w_0(k-1), ..., w_0(k-h2) per run.
            z0 = np.broadcast_to(np.array(sc.agents[0].x0, dtype=float), (R, n)).copy()
            z0_prev, z0_step = z0, np.zeros((R, n))
            w0_hist: deque[np.ndarray] = deque(maxlen=max(self.h2, 1))
            Ap_T = [np.linalg.matrix_power(self.A, p).T for p in range(self.h2)]
            ff = np.zeros(m)  # the feed-forward u_0 cancels in the leader frame
            # shifts[j]: what a copy loses when carried to step j (late packets need the past)
            shifts = np.zeros((self.T + 1, R, n)) if late is not None else None
        else:
            ff = self.u0

        ms = np.empty((R, T))
        dropped_n = np.empty((R, T), dtype=np.int64)
        attacked_sum = np.zeros(R)
        if keep:
            out = {k: np.empty((R, T, n_agents, n)) for k in ("x", "z", "x_hat")}
            out["u"] = np.empty((R, T, n_agents, m))
            out["attacked"] = np.zeros((R, T, n_agents), dtype=bool)
        every = max(1, T // 50)
        for k in range(T):
            x = x_hist[0]
            # 1. measurement, y~ (4), Kalman update (6); P and K shared by every run and agent.
            if k >= self.h2:
                y = _mm(x_hist[-1], C_T) + V[k]
                past = _input_sum(u_hist, ABt, self.h)
                y_t = y if past is None else y + _mm(past, Cb_T)
                if lead and self.h2 > 0:  # the leader's coloured noise of (4), common to all
                    omega = sum(_mm(w0, Ap_T[p]) for p, w0 in enumerate(w0_hist))
                    y_t = y_t - _mm(omega, Cb_T)[:, None]
                PHT = P @ Cb_T
                K = PHT @ np.linalg.inv(self.Cb @ PHT + dyn.R)
                x_hat = x_hat + _mm(y_t - _mm(x_hat, Cb_T), K.T)
                I_KH = I_n - K @ self.Cb
                P = I_KH @ P @ I_KH.T + K @ dyn.R @ K.T  # filterpy's Joseph form
            u_prev = u_hist[0]
            # 2. DoS: one uniform per chain and step, runs capped at d; each edge's fate.
            att = attack.step(k, U[k], [a[k] for a in MU])
            attacked, drop = att.attacked, att.drop
            # 3. predictor (7)-(8) per edge: the delivered copy, or the last one propagated.
            if mode == "predict":
                prop = _mm(est, A_T) + drive_u0
            elif mode == "hold":
                prop = _mm(est, A_T) + _mm(last_u, Bb_T)
            else:
                prop = est
            if lead:  # the copies are relative to z_0: take off the leader's own step
                shift = z0_step if mode != "none" else z0 - z0_prev
                prop = prop - shift[:, None]
                if late is not None:
                    shifts[k] = shift
            if late is None:
                got = fates(self.links, None, drop) == DELIVERED  # in process every packet comes
                g3 = got[..., None]
                est = np.where(g3, np.take(x_hat, snd, axis=1), prop)
                sent_u = np.take(u_prev, snd, axis=1)
                if lead and k >= 1:  # hold propagates the sender's absolute u(k-1) = u' + u_0
                    sent_u = sent_u + self.u0
                last_u = np.where(g3, sent_u, last_u)
                lost_n = (~got).sum(axis=1)
            else:  # delay models: packets of earlier steps, predicted forward by their age
                sent_u = np.take(u_prev, snd, axis=1)
                if lead and k >= 1:
                    sent_u = sent_u + self.u0
                late.send(k, att.tau, np.take(x_hat, snd, axis=1), sent_u)
                got, x_new, u_new, lost_n = late.arrive(
                    k, drop, A_T, Bb_T, drive_u0, mode, shift=shifts if lead else None
                )
                g3 = got[..., None]
                est = np.where(g3, x_new, prop)
                last_u = np.where(g3, u_new, last_u)
            heard |= got
            # 4. protocol (9): G_i sum_j w_ij ((x*_j - f_j) - (x^_i - f_i)) + u_0.
            me = x_hat - self.f
            diff = (est - self.f[snd]) - np.take(me, self.rcv, axis=1)
            terms[:, :E] = np.where(heard[..., None], self.wgt[:, None] * diff, 0.0)
            drive = np.take(terms, self.table[0], axis=1)
            for col in self.table[1:]:
                drive = drive + np.take(terms, col, axis=1)
            u = np.empty((R, n_agents, m))
            u[:, 0] = ff
            if self.G_common is not None:
                u[:, 1:] = _mm(drive, self.G_common) + ff
            else:
                u[:, 1:] = (drive[..., None, :] @ self.Gt)[..., 0, :] + ff
            # Consensus error on z (3), before this step's input enters the sums.
            past1 = _input_sum(u_hist, ABt, self.h1)
            z = x if past1 is None else x + past1
            ms[:, k] = consensus_error(z, self.f)
            dropped_n[:, k] = lost_n
            attacked_sum += attacked.sum(axis=1)
            if keep:
                out["x"][:, k], out["z"][:, k], out["x_hat"][:, k] = x, z, x_hat
                out["u"][:, k] = u
                out["attacked"][:, k, 1:] = attacked
            # 5. Kalman predict; the plant applies u(k-h1) (1).
            x_hat = _mm(x_hat, A_T) + _mm(u, Bb_T)
            P = self.A @ P @ A_T + dyn.Q
            applied = u if self.h1 == 0 else u_hist[self.h1 - 1]
            if lead:  # the leader's w_0(k) moves the origin: every agent sees -w_0(k)
                w0 = W[k][:, 0]
                x_hat = x_hat - w0[:, None]
                x_hist.appendleft(_mm(x, A_T) + _mm(applied, B_T) + (W[k] - w0[:, None]))
                z0_step = drive_u0 + w0  # z_0(k+1) - A z_0(k), (5) with u_0(k)
                z0_prev, z0 = z0, _mm(z0, A_T) + z0_step
                w0_hist.appendleft(w0)
            else:
                x_hist.appendleft(_mm(x, A_T) + _mm(applied, B_T) + W[k])
            u_hist.appendleft(u)
            if (k + 1) % every == 0 or k + 1 == T:
                tick(every if (k + 1) % every == 0 else (k + 1) % every)
        share = attacked_sum / (T * max(F, 1))
        frame = "leader" if lead else "absolute"
        if not keep:
            return BatchResult(ms, share, dropped_n, frame=frame)
        return BatchResult(ms, share, dropped_n, **out, frame=frame)


def _mm(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """X @ M over the last axis, as one 2-D product (much faster than numpy's stacked one)."""
    return (X.reshape(-1, X.shape[-1]) @ M).reshape(*X.shape[:-1], M.shape[-1])


def _input_sum(u_hist: deque, ABt: list[np.ndarray], count: int) -> np.ndarray | None:
    """sum_{p<count} A^p B_bar u(k-1-p), the sums of (3) and (4); None when empty."""
    total = None
    for p in range(count):
        term = _mm(u_hist[p], ABt[p])
        total = term if total is None else total + term
    return total
