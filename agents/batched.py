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

The engine returns a :class:`BatchResult` (agents/batched_result.py). Random numbers come
from a :class:`Draws` (agents/batched_draws.py). :func:`reference_draws` reads the very
streams the per-agent reference uses (testudo.agents.noise: one generator per (seed, run,
agent), l normals for v(k) then n for w(k) per step; one uniform per attack chain and step),
so that by default run r of the engine equals ``agents.simulate.run_once(scenario, run=r)``
to rounding. :func:`fast_draws` uses one generator per chunk of runs instead: statistically
the same, not the reference's numbers.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable
from typing import Literal

import numpy as np

from testudo.agents.attack_streams import attack_chains, model_units, model_widths
from testudo.agents.batched_draws import Draws as Draws
from testudo.agents.batched_draws import fast_draws as fast_draws
from testudo.agents.batched_draws import reference_draws as reference_draws
from testudo.agents.batched_result import BatchResult as BatchResult
from testudo.agents.batched_result import Frame as Frame
from testudo.agents.delivery import DELIVERED, DelayLine, Links, fates
from testudo.agents.dos import AttackProcess
from testudo.agents.measures import consensus_error
from testudo.agents.noise import sqrt_factor
from testudo.agents.plugin_batch import BatchedPlugins, batch_ready
from testudo.agents.trajectory import Trajectory
from testudo.agents.transform import DelayFreeTransform
from testudo.model.errors import ScenarioError
from testudo.model.scenario import Scenario


def users_code(scenario: Scenario) -> bool:
    """The scenario runs a user's code that the batched engine cannot host: its own [protocol]
    controller or a plug-in attacker without decide_batch (testudo.agents.plugin_batch); those
    run on the per-agent loop, in absolute coordinates, which drivers then pick."""
    return scenario.controller is not None or not batch_ready(scenario)


def batchable(scenario: Scenario) -> bool:
    """The batched engine covers `scenario`: no deception attacks and no detector (those run
    per agent, by testudo.agents.simulate, which `simulate` then picks)."""
    return not scenario.attack.deceptions and scenario.detector.kind == "none"


# Runs are simulated in chunks whose draws fit in about this many bytes.
_CHUNK_BYTES = 64 * 2**20

Progress = Callable[[int, int], None]  # (agent-steps done, agent-steps total)
FRAMES: tuple[str, ...] = ("absolute", "leader")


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
    if scenario.attack.plugin and (not batch_ready(scenario) or frame == "leader"):
        raise ScenarioError(
            f"{scenario.path}: attack.plugin: the batched engine hosts only plug-in attackers "
            "with decide_batch, in the absolute frame; the reference engine hosts every one"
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
        parts.append(engine.run(part, trajectories, lambda s, w=hi - lo: tick(s, w),
                                first=first_run + lo))  # fmt: skip
    if len(parts) == 1:
        return parts[0]
    return BatchResult.joined(parts)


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
        self.ABt = [M.T for M in self.AB]
        self.drive_u0 = self.Bb @ self.u0  # B_bar u_0, as NeighbourPredictor computes it
        self.Ap_T = [np.linalg.matrix_power(self.A, p).T for p in range(self.h2)]
        self.ff = np.zeros(dyn.m) if leader_frame else self.u0  # u_0 cancels in the leader frame

    def run(
        self, draws: Draws, keep: bool, tick: Callable[[int], None], *, first: int = 0
    ) -> BatchResult:
        """Runs first .. first + draws.runs - 1 of `draws`, step by step in the module doc's
        five phases: _measure (1), the attack (2) with the plug-ins' decide_batch, _copies (3),
        _inputs (4) with the consensus error, _advance (5).

        Args:
            draws: the chunk's random numbers.
            keep: keep the trajectories (x, z, x_hat, u, attacked) too.
            tick: called with the steps done since its last call.
            first: the index of the chunk's first run (a plug-in's rng per run).
        """
        T, sc, n, m = self.T, self.sc, self.dyn.n, self.dyn.m
        R, n_agents = draws.runs, len(sc.agents)
        E, F = len(self.snd), n_agents - 1
        attack = AttackProcess(sc, runs=R)
        plugins = BatchedPlugins(sc, self.links, R, first) if sc.attack.plugin else None
        # Step-major noise: [step, run, agent, .] and [step, run, chain].
        V = np.ascontiguousarray(
            np.moveaxis(_mm(draws.normals[..., : self.dyn.l], self.Fr.T), 2, 0)
        )
        W = np.ascontiguousarray(
            np.moveaxis(_mm(draws.normals[..., self.dyn.l :], self.Fq.T), 2, 0)
        )
        U = np.ascontiguousarray(np.moveaxis(draws.uniforms, 2, 0))
        MU = [np.ascontiguousarray(np.moveaxis(a, 2, 0)) for a in draws.models]  # [step, ...]
        late = DelayLine(self.sc.attack.max_delay, R, E, n, m) if attack.has_delay else None
        st = self._start(R, late is not None)
        ms = np.empty((R, T))
        dropped_n = np.empty((R, T), dtype=np.int64)
        attacked_sum = np.zeros(R)
        if keep:
            out = {k: np.empty((R, T, n_agents, n)) for k in ("x", "z", "x_hat")}
            out["u"] = np.empty((R, T, n_agents, m))
            out["attacked"] = np.zeros((R, T, n_agents), dtype=bool)
        every = max(1, T // 50)
        for k in range(T):
            x = st.x_hist[0]
            if k >= self.h2:
                self._measure(st, V[k])
            # 2. DoS: one uniform per chain and step, runs capped at d; each edge's fate.
            att = attack.step(k, U[k], [a[k] for a in MU])
            attacked, drop = att.attacked, att.drop
            if plugins is not None:  # plug-in attackers with decide_batch (plugin_batch.py)
                attacked, drop = plugins.merge(k, st.x_hat, st.u_hist[0], x, attack, attacked, drop)
            lost_n = self._copies(k, st, att, late, drop)
            u = self._inputs(st)
            # Consensus error on z (3), before this step's input enters the sums.
            past1 = _input_sum(st.u_hist, self.ABt, self.h1)
            z = x if past1 is None else x + past1
            ms[:, k] = consensus_error(z, self.f)
            dropped_n[:, k] = lost_n
            attacked_sum += attacked.sum(axis=1)
            if keep:
                out["x"][:, k], out["z"][:, k], out["x_hat"][:, k] = x, z, st.x_hat
                out["u"][:, k] = u
                out["attacked"][:, k, 1:] = attacked
            self._advance(st, x, u, W[k])
            if (k + 1) % every == 0 or k + 1 == T:
                tick(every if (k + 1) % every == 0 else (k + 1) % every)
        share = attacked_sum / (T * max(F, 1))
        frame = "leader" if self.lead else "absolute"
        if not keep:
            return BatchResult(ms, share, dropped_n, frame=frame)
        return BatchResult(ms, share, dropped_n, Trajectory(**out, dropped=dropped_n), frame=frame)

    def _start(self, R: int, delayed: bool) -> _Loop:
        """The loop's state at step 0 for R runs (`delayed`: a delay model, keep the shifts)."""
        n, m, n_agents, E = self.dyn.n, self.dyn.m, len(self.sc.agents), len(self.snd)
        x = np.ascontiguousarray(np.broadcast_to(self.x0, (R, n_agents, n)), dtype=float)
        zero_u = np.zeros((R, n_agents, m))
        st = _Loop(
            x_hist=deque([x], maxlen=self.h2 + 1),
            u_hist=deque([zero_u] * max(self.h, 1), maxlen=max(self.h, 1)),
            x_hat=x.copy(),  # z(0) = x(0) (5)
            P=np.array(self.dyn.P0),  # P(0|-1), as agents/observer.py
            est=np.zeros((R, E, n)),
            last_u=np.zeros((R, E, m)),
            heard=np.zeros((R, E), dtype=bool),
            terms=np.zeros((R, E + 1, n)),  # slot E stays zero: the pad of self.table
        )
        if self.lead:
            st.z0 = np.broadcast_to(np.array(self.sc.agents[0].x0, dtype=float), (R, n)).copy()
            st.z0_prev, st.z0_step = st.z0, np.zeros((R, n))
            st.w0_hist = deque(maxlen=max(self.h2, 1))
            # shifts[j]: what a copy loses when carried to step j (late packets need the past)
            st.shifts = np.zeros((self.T + 1, R, n)) if delayed else None
        return st

    def _measure(self, st: _Loop, v: np.ndarray) -> None:
        """1. The measurement y(k) = C x(k-h2) + v(k) (1), y~ (4), the Kalman update (6); P and
        K shared by every run and agent."""
        y = _mm(st.x_hist[-1], self.C.T) + v
        past = _input_sum(st.u_hist, self.ABt, self.h)
        y_t = y if past is None else y + _mm(past, self.Cb.T)
        if self.lead and self.h2 > 0:  # the leader's coloured noise of (4), common to all
            omega = sum(_mm(w0, self.Ap_T[p]) for p, w0 in enumerate(st.w0_hist))
            y_t = y_t - _mm(omega, self.Cb.T)[:, None]
        PHT = st.P @ self.Cb.T
        K = PHT @ np.linalg.inv(self.Cb @ PHT + self.dyn.R)
        st.x_hat = st.x_hat + _mm(y_t - _mm(st.x_hat, self.Cb.T), K.T)
        I_KH = np.eye(self.dyn.n) - K @ self.Cb
        st.P = I_KH @ st.P @ I_KH.T + K @ self.dyn.R @ K.T  # filterpy's Joseph form

    def _copies(
        self, k: int, st: _Loop, att, late: DelayLine | None, drop: np.ndarray
    ) -> np.ndarray:
        """3. The predictor (7)-(8) per edge: the delivered copy, or the last one propagated.

        Args:
            drop: [run, edge] the packets the attack drops at step k (a plug-in's merged in).

        Returns:
            [run] the number of edges whose packet was lost at step k.
        """
        A_T, Bb_T, mode, snd = self.A.T, self.Bb.T, self.sc.compensation, self.snd
        u_prev = st.u_hist[0]
        if mode == "predict":
            prop = _mm(st.est, A_T) + self.drive_u0
        elif mode == "hold":
            prop = _mm(st.est, A_T) + _mm(st.last_u, Bb_T)
        else:
            prop = st.est
        if self.lead:  # the copies are relative to z_0: take off the leader's own step
            shift = st.z0_step if mode != "none" else st.z0 - st.z0_prev
            prop = prop - shift[:, None]
            if late is not None:
                st.shifts[k] = shift
        if late is None:
            got = fates(self.links, None, drop) == DELIVERED  # in process every packet comes
            g3 = got[..., None]
            st.est = np.where(g3, np.take(st.x_hat, snd, axis=1), prop)
            sent_u = np.take(u_prev, snd, axis=1)
            if self.lead and k >= 1:  # hold propagates the sender's absolute u(k-1) = u' + u_0
                sent_u = sent_u + self.u0
            st.last_u = np.where(g3, sent_u, st.last_u)
            lost_n = (~got).sum(axis=1)
        else:  # delay models: packets of earlier steps, predicted forward by their age
            sent_u = np.take(u_prev, snd, axis=1)
            if self.lead and k >= 1:
                sent_u = sent_u + self.u0
            late.send(k, att.tau, np.take(st.x_hat, snd, axis=1), sent_u)
            shifts = st.shifts if self.lead else None
            got, x_new, u_new, lost_n = late.arrive(
                k, drop, A_T, Bb_T, self.drive_u0, mode, shift=shifts
            )
            g3 = got[..., None]
            st.est = np.where(g3, x_new, prop)
            st.last_u = np.where(g3, u_new, st.last_u)
        st.heard |= got
        return lost_n

    def _inputs(self, st: _Loop) -> np.ndarray:
        """4. The protocol (9): G_i sum_j w_ij ((x*_j - f_j) - (x^_i - f_i)) + u_0.

        Returns:
            [run, agent, m] the inputs u(k) (the leader's: the feed-forward).
        """
        me = st.x_hat - self.f
        diff = (st.est - self.f[self.snd]) - np.take(me, self.rcv, axis=1)
        E = len(self.snd)
        st.terms[:, :E] = np.where(st.heard[..., None], self.wgt[:, None] * diff, 0.0)
        drive = np.take(st.terms, self.table[0], axis=1)
        for col in self.table[1:]:
            drive = drive + np.take(st.terms, col, axis=1)
        R, n_agents = st.x_hat.shape[0], len(self.sc.agents)
        u = np.empty((R, n_agents, self.dyn.m))
        u[:, 0] = self.ff
        if self.G_common is not None:
            u[:, 1:] = _mm(drive, self.G_common) + self.ff
        else:
            u[:, 1:] = (drive[..., None, :] @ self.Gt)[..., 0, :] + self.ff
        return u

    def _advance(self, st: _Loop, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> None:
        """5. The Kalman predict; the plant x(k+1) = A x(k) + B u(k-h1) + w(k) (1)."""
        A_T, B_T = self.A.T, self.B.T
        st.x_hat = _mm(st.x_hat, A_T) + _mm(u, self.Bb.T)
        st.P = self.A @ st.P @ A_T + self.dyn.Q
        applied = u if self.h1 == 0 else st.u_hist[self.h1 - 1]
        if self.lead:  # the leader's w_0(k) moves the origin: every agent sees -w_0(k)
            w0 = w[:, 0]
            st.x_hat = st.x_hat - w0[:, None]
            st.x_hist.appendleft(_mm(x, A_T) + _mm(applied, B_T) + (w - w0[:, None]))
            st.z0_step = self.drive_u0 + w0  # z_0(k+1) - A z_0(k), (5) with u_0(k)
            st.z0_prev, st.z0 = st.z0, _mm(st.z0, A_T) + st.z0_step
            st.w0_hist.appendleft(w0)
        else:
            st.x_hist.appendleft(_mm(x, A_T) + _mm(applied, B_T) + w)
        st.u_hist.appendleft(u)


@dataclasses.dataclass(eq=False)
class _Loop:
    """The batched loop's state for R runs between two steps (_Engine.run's phases change it).

    Args:
        x_hist: x(k), ..., x(k-h2), each [run, agent, n].
        u_hist: u(k-1), ..., u(k-h), each [run, agent, m].
        x_hat: [run, agent, n] each agent's estimate x^ (5)-(6).
        P: [n, n] the filter's covariance, shared by every run and agent.
        est: [run, edge, n] the receiver's copy of x^_sender, per edge (7)-(8).
        last_u: [run, edge, m] the sender's input of the last packet heard (hold).
        heard: [run, edge] the sender was heard at least once.
        terms: [run, edge + 1, n] the terms of (9); slot `edge` stays zero.
        z0, z0_prev, z0_step: leader frame: the leader's true z_0(k), z_0(k-1) and its step.
        w0_hist: leader frame: w_0(k-1), ..., w_0(k-h2).
        shifts: leader frame with a delay model: [step, run, n] what a copy loses when
            carried to that step.
    """

    x_hist: deque[np.ndarray]
    u_hist: deque[np.ndarray]
    x_hat: np.ndarray
    P: np.ndarray
    est: np.ndarray
    last_u: np.ndarray
    heard: np.ndarray
    terms: np.ndarray
    z0: np.ndarray | None = None
    z0_prev: np.ndarray | None = None
    z0_step: np.ndarray | None = None
    w0_hist: deque[np.ndarray] | None = None
    shifts: np.ndarray | None = None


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
