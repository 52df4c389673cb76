"""Figures of one run (matplotlib, Agg backend: no display needed), and the compare overlay.

- formation.png: the agents in the plane, drawn as the scenario's [view] says: `position =
  [i, j]` takes the true state's components i, j; `speed_heading = [v, theta]` integrates
  p(k+1) = p(k) + dt v(k) (cos theta(k), sin theta(k)) from the origin (dead reckoning);
- states.png: each state component of every agent against time, the attacked steps shaded
  (darker when more receivers are attacked), as in the paper's velocity and heading figures;
  each axis is labelled with the scenario's [view] state_names (default x[c]);
- consensus.png: ms consensus error and every follower's e_i(k) on a log axis;
- attacks.png: the raster alpha_i(k), agent x step;
- blackout.png: the error of each receiver's belief x*_j (7) on dropped steps, against the
  age of the last packet it has from j;
- latency.png (real-time records only): a histogram of arrival - sent per directed link, one
  panel per receiver, the deadline marked (analysis/timing.py);
- losses.png: the loss timeline, receiver x step: the share of the receiver's in-packets of
  step k that were not on time (dropped, late, held or never sent).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

from testudo.agents.fate_table import NONE, edge_of
from testudo.agents.timing import ON_TIME
from testudo.analysis.metrics import blackout_errors, formation_errors
from testudo.analysis.reader import RunData
from testudo.analysis.timing import fates_of, is_realtime

matplotlib.use("Agg")  # before pyplot: files only, no display
import matplotlib.pyplot as plt

FIGSIZE = (8.0, 4.5)
DPI = 100


def plane_positions(run: RunData) -> tuple[np.ndarray, str]:
    """Positions [step, agent, 2] in the plane from the true states, and how they were made."""
    view = run.scenario.view
    if view is None:
        if run.x.shape[2] >= 2:
            return run.x[:, :, :2], "no [view]: state components 0 and 1"
        return np.concatenate([run.x, np.zeros_like(run.x)], axis=2), "no [view]: x[0]"
    i, j = view.components
    if view.kind == "position":
        return run.x[:, :, [i, j]], f"position = state components [{i}, {j}]"
    v, th = run.x[:, :, i], run.x[:, :, j]
    dt = run.scenario.run.dt
    step = dt * np.stack([v * np.cos(th), v * np.sin(th)], axis=-1)
    p = np.zeros_like(step)
    p[1:] = np.cumsum(step[:-1], axis=0)
    return p, f"integrated from speed x{i} and heading x{j}, dt = {dt}"


def _shade(ax, run: RunData) -> None:
    """Attacked steps as a background band: darker when more receivers are attacked."""
    count = run.attacked[:, 1:].sum(axis=1).astype(float)
    if not count.any():
        return
    lo, hi = ax.get_ylim()
    t = run.t
    ax.imshow(
        count[None, :],
        extent=(t[0], t[-1] + run.scenario.run.dt, lo, hi),
        aspect="auto",
        cmap="Reds",
        vmin=0,
        vmax=max(1, run.attacked.shape[1] - 1) * 1.5,
        alpha=0.5,
        interpolation="nearest",
        origin="lower",
        zorder=0,
    )
    ax.set_ylim(lo, hi)


def _finite_limits(ax, values: np.ndarray) -> None:
    v = values[np.isfinite(values)]
    if v.size:
        lo, hi = float(v.min()), float(v.max())
        pad = 0.05 * (hi - lo) or 1.0
        ax.set_ylim(lo - pad, hi + pad)


def figure_formation(run: RunData, path: Path) -> Path:
    """The agents' paths in the plane of the scenario's [view], marked at six steps.

    Args:
        run: the run (testudo.analysis.reader.RunData: arrays [step, agent, component]).
        path: the PNG to write.

    Returns:
        The path written.
    """
    p, how = plane_positions(run)
    fig, ax = plt.subplots(figsize=(6.0, 6.0), dpi=DPI)
    colors = plt.cm.tab10(np.arange(p.shape[1]) % 10)
    marks = np.linspace(0, run.steps - 1, min(run.steps, 6)).astype(int)
    for a in range(p.shape[1]):
        ax.plot(p[:, a, 0], p[:, a, 1], color=colors[a], lw=1.0, label=f"agent {a}")
        ax.plot(p[marks, a, 0], p[marks, a, 1], "o", color=colors[a], ms=3)
        ax.plot(p[-1, a, 0], p[-1, a, 1], "o", color=colors[a], ms=8, mec="k")
    for k in marks[1:]:  # the formation's shape at a few instants
        ax.plot(p[k, :, 0], p[k, :, 1], color="0.6", lw=0.6, ls=":")
    ax.set_title(f"{run.scenario.name}: formation in the plane ({how})", fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def figure_states(run: RunData, path: Path) -> Path:
    """Every state component of every agent over time, one panel per component.

    Args:
        run: the run (testudo.analysis.reader.RunData: arrays [step, agent, component]).
        path: the PNG to write.

    Returns:
        The path written.
    """
    n = run.x.shape[2]
    fig, axes = plt.subplots(n, 1, figsize=(8.0, 2.2 * n + 0.6), dpi=DPI, sharex=True)
    axes = np.atleast_1d(axes)
    for c, ax in enumerate(axes):
        for a in range(run.x.shape[1]):
            ax.plot(run.t, run.x[:, a, c], lw=0.9, label=f"agent {a}", zorder=2)
        _finite_limits(ax, run.x[:, :, c])
        _shade(ax, run)
        ax.set_ylabel(run.scenario.state_labels[c])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=min(run.x.shape[1], 7), loc="upper left")
    axes[0].set_title(f"{run.scenario.name}: states (shaded: attacked steps)", fontsize=9)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def figure_consensus(run: RunData, metrics: dict, path: Path) -> Path:
    """Each follower's formation error e_i(k) and the Monte Carlo mean, on a log axis.

    Args:
        run: the run (testudo.analysis.reader.RunData).
        metrics: the run's analysis (testudo.analysis.metrics.analyse), for ms_consensus_error.
        path: the PNG to write.

    Returns:
        The path written.
    """
    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    e = formation_errors(run)
    for f in range(e.shape[1]):
        ax.semilogy(run.t, e[:, f], lw=0.5, alpha=0.5, label=f"e_{f + 1}")
    ms = np.array([np.nan if v is None else v for v in metrics["ms_consensus_error"]])
    ax.semilogy(run.t, ms, "k", lw=1.4, label="mean over followers")
    if metrics["noise_floor"] is not None and not metrics["diverged"]:
        ax.axhline(metrics["noise_floor"], color="k", ls="--", lw=0.8, label="noise floor")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("||z_i - z_0 - f_i||^2")
    ax.set_title(f"{run.scenario.name}: consensus error", fontsize=9)
    ax.legend(fontsize=7, ncol=4)
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def figure_attacks(run: RunData, path: Path) -> Path:
    """Which receiver was attacked at which step, black where attacked.

    Args:
        run: the run (testudo.analysis.reader.RunData: arrays [step, agent, component]).
        path: the PNG to write.

    Returns:
        The path written.
    """
    fig, ax = plt.subplots(figsize=(8.0, 0.4 * run.attacked.shape[1] + 1.2), dpi=DPI)
    ax.imshow(
        run.attacked.T,
        aspect="auto",
        cmap="Greys",
        interpolation="nearest",
        extent=(-0.5, run.steps - 0.5, run.attacked.shape[1] - 0.5, -0.5),
    )
    ax.set_yticks(range(run.attacked.shape[1]))
    ax.set_xlabel("step k")
    ax.set_ylabel("receiver i")
    ax.set_title(f"{run.scenario.name}: attacked receivers alpha_i(k) (black)", fontsize=9)
    return _save(fig, path)


def figure_blackout(run: RunData, path: Path, blackout: dict | None = None) -> Path:
    """The squared prediction error of a missing neighbour against its age, per receiver.

    Args:
        run: the run (testudo.analysis.reader.RunData).
        path: the PNG to write.
        blackout: the errors by receiver (testudo.analysis.metrics.blackout_errors), computed
            when not given.

    Returns:
        The path written.
    """
    blackout = blackout_errors(run) if blackout is None else blackout
    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    for r, b in blackout.items():
        if b["sq"].size:
            ages = np.unique(b["age"])
            rms = [np.sqrt(np.mean(b["sq"][b["age"] == a])) for a in ages]
            ax.semilogy(ages, rms, "o-", ms=3, lw=1, label=f"receiver {r}")
    ax.set_xlabel("steps since the last packet from the neighbour")
    ax.set_ylabel("RMS ||x*_j - z_j||")
    ax.set_title(
        f"{run.scenario.name}: neighbour belief error during blackouts "
        f"(compensation {run.scenario.compensation!r})",
        fontsize=9,
    )
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no packet was dropped", ha="center", transform=ax.transAxes)
    return _save(fig, path)


def figure_compare(labels: list[str], series: list[np.ndarray], dts: list[float], path: Path):
    """Consensus errors of several runs on one log axis."""
    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    for label, ms, dt in zip(labels, series, dts, strict=True):
        ax.semilogy(np.arange(len(ms)) * dt, ms, lw=1.0, label=label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mean ||z_i - z_0 - f_i||^2")
    ax.set_title("consensus error, run by run", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def all_figures(run: RunData, metrics: dict, out_dir: Path, blackout: dict | None = None):
    """Every figure of one run into `out_dir`; returns {name: path}."""
    out = Path(out_dir)
    return {
        "formation": figure_formation(run, out / "formation.png"),
        "states": figure_states(run, out / "states.png"),
        "consensus": figure_consensus(run, metrics, out / "consensus.png"),
        "attacks": figure_attacks(run, out / "attacks.png"),
        "blackout": figure_blackout(run, out / "blackout.png", blackout),
        **timing_figures(run, metrics["timing"], out),
    }


def figure_latency(run: RunData, path: Path) -> Path | None:
    """Latency histograms per link; None for a record without latencies (lockstep)."""
    if not is_realtime(run):
        return None
    f = fates_of(run)[0]
    came = (f.arrival_ns != NONE) & (f.step < run.steps)
    ms = (f.arrival_ns[came] - f.sent_ns[came]) / 1e6
    s, r = f.sender[came], f.receiver[came]
    lat = {pair: ms[(s == pair[0]) & (r == pair[1])].tolist()
           for pair in sorted(set(zip(s.tolist(), r.tolist(), strict=True)))}  # fmt: skip
    if not lat:
        return None
    receivers = sorted({r for _, r in lat})
    fig, axes = plt.subplots(len(receivers), 1, figsize=(FIGSIZE[0], 1.6 * len(receivers) + 1),
                             sharex=True, squeeze=False)  # fmt: skip
    info = run.run_info["timing"]
    deadline_ms = info["deadline"] * info["period_ms"]
    top = max(max(v) for v in lat.values())
    bins = np.linspace(0.0, max(top, deadline_ms) * 1.05 + 1e-9, 41)
    for ax, r in zip(axes[:, 0], receivers, strict=True):
        for (s, rr), v in sorted(lat.items()):
            if rr == r:
                ax.hist(v, bins=bins, histtype="step", label=f"{s} -> {r}")
        ax.axvline(deadline_ms, color="k", linestyle="--", linewidth=1)
        ax.set_ylabel("packets")
        ax.legend(fontsize="small", loc="upper right")
    axes[-1, 0].set_xlabel(f"latency (ms); dashed: the deadline, {deadline_ms:g} ms after the tick")
    fig.suptitle("latency per link (arrival - sent)")
    fig.tight_layout()
    return _save(fig, path)


def figure_losses(run: RunData, timing: dict, path: Path) -> Path:
    """Loss timeline: per receiver and step the share of its in-packets not on time."""
    sc, T = run.scenario, run.steps
    edge = {(e.sender, e.receiver): j for j, e in enumerate(sc.edges)}
    on_time = np.zeros((T, len(sc.edges)), dtype=bool)
    if is_realtime(run):
        f = fates_of(run)[0]
        rows = (f.step < T) & (f.fate == f.code(ON_TIME))
        on_time[f.step[rows], edge_of(edge, f.sender[rows], f.receiver[rows])] = True
    else:
        on_time = (run.fate == 1) & (run.delay == 0)
    rows = []
    for a in sc.agents[1:]:
        cols = [j for j, e in enumerate(sc.edges) if e.receiver == a.id]
        rows.append(1.0 - on_time[:, cols].mean(axis=1))
    fig, ax = plt.subplots(figsize=FIGSIZE)
    im = ax.imshow(np.array(rows), aspect="auto", interpolation="nearest", cmap="Reds",
                   vmin=0, vmax=1, extent=(-0.5, T - 0.5, len(rows) + 0.5, 0.5))  # fmt: skip
    ax.set_xlabel("step k")
    ax.set_ylabel("receiver")
    ax.set_yticks(range(1, len(rows) + 1))
    fig.colorbar(im, ax=ax, label="share of in-packets lost (not on time)")
    ax.set_title(f"loss timeline ({timing['mode']})")
    fig.tight_layout()
    return _save(fig, path)


def timing_figures(run: RunData, timing: dict, out_dir: Path) -> dict[str, Path]:
    """The timing figures of one run into `out_dir`."""
    out = Path(out_dir)
    figs = {"losses": figure_losses(run, timing, out / "losses.png")}
    lat = figure_latency(run, out / "latency.png")
    if lat is not None:
        figs["latency"] = lat
    return figs


_AXIS_LABELS = {
    "alpha": "attack probability alpha",
    "max_burst": "max burst d",
    "mean_loss": "Gilbert-Elliott mean loss",
    "mean_burst": "Gilbert-Elliott mean burst",
}


def figure_sweep(res: dict, directory: Path) -> list[Path]:
    """One heat map of log10(noise floor) over the sweep's two axes (alpha and d, or the
    Gilbert-Elliott mean loss and burst) per mode; diverged cells marked."""
    matplotlib.use("Agg")

    directory.mkdir(parents=True, exist_ok=True)
    rows, cols = res.get("rows", "alpha"), res.get("cols", "max_burst")
    alphas, bursts = res[rows], res[cols]
    finite = [
        v
        for g in res["modes"].values()
        for row, div in zip(g["noise_floor"], g["diverged"], strict=True)
        for v, bad in zip(row, div, strict=True)
        if v is not None and not bad and v > 0
    ]
    # One colour scale for all modes, so the figures compare at a glance.
    lo, hi = (np.log10(min(finite)), np.log10(max(finite))) if finite else (0.0, 1.0)
    paths = []
    for mode, g in res["modes"].items():
        floor = np.array([[np.nan if v is None else v for v in row] for row in g["noise_floor"]])
        div = np.array(g["diverged"])
        with np.errstate(divide="ignore", invalid="ignore"):
            img = np.where(div | ~(floor > 0), np.nan, np.log10(floor))
        fig, ax = plt.subplots(figsize=(max(5.0, 1.5 + 0.9 * len(bursts)), 1.5 + 0.4 * len(alphas)))
        cmap = plt.get_cmap("viridis").with_extremes(bad="0.85")  # diverged: grey, red x
        mesh = ax.imshow(img, origin="lower", aspect="auto", cmap=cmap, vmin=lo, vmax=hi)
        for i, j in zip(*np.nonzero(div), strict=True):
            ax.text(j, i, "x", ha="center", va="center", color="red", fontweight="bold")
        ax.set_xticks(range(len(bursts)), [f"{d:g}" for d in bursts])
        ax.set_yticks(range(len(alphas)), [f"{a:.2f}" for a in alphas])
        ax.set_xlabel(_AXIS_LABELS.get(cols, cols))
        ax.set_ylabel(_AXIS_LABELS.get(rows, rows))
        ax.set_title(f"{res['scenario']}\ncompensation {mode!r} (x: diverges)", fontsize=10)
        fig.colorbar(mesh, ax=ax, label="log10 noise floor")
        fig.tight_layout()
        path = directory / f"sweep-{mode}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
