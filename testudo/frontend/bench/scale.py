"""The scale figure: steady-state steps/s and peak memory of `testudo run` against N followers.

    python -m testudo.frontend.bench.scale docs/figures/scale.png

runs the fleets of testudo/frontend/bench/fleet.py for N = 7, 25, 100, 250, 1000 followers (agents
packed
by runs.per_process), prints one JSON line per run and draws the figure: per-step time (ms, the
inverse of the steady-state rate) and peak memory (sum of RSS) against N, log-log.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt

from testudo.frontend.bench.runs import fleet_run

SIZES = {7: 1500, 25: 600, 100: 300, 250: 120, 1000: 50}  # followers -> steps (~10 s each)


def measure(sizes: dict[int, int] = SIZES) -> list[dict]:
    """One fleet run per size, each printed as a JSON line as it ends.

    Args:
        sizes: {followers: steps}.

    Returns:
        One dict per run: its RunTiming's fields and "followers".
    """
    out = []
    with tempfile.TemporaryDirectory(prefix="testudo-scale-") as tmp:
        for n, steps in sizes.items():
            t = dataclasses.asdict(fleet_run(n, Path(tmp), steps=steps))
            t["followers"] = n
            print(json.dumps(t), flush=True)
            out.append(t)
    return out


def plot(rows: list[dict], path: Path) -> None:
    """The scale figure: time per step and peak memory against the followers, log-log.

    Args:
        rows: what `measure` gave.
        path: the PNG to write.
    """
    matplotlib.use("Agg")

    n = [r["followers"] for r in rows]
    ms = [1e3 / r["steps_per_s"] for r in rows]
    mem = [r["peak_rss_mib"] / 1024 for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.loglog(n, ms, "o-", label="time per step (steady state)")
    for x, y, r in zip(n, ms, rows, strict=True):
        ax.annotate(f"{r['steps_per_s']:.0f}/s, {r['processes']}p", (x, y), fontsize=7,
                    textcoords="offset points", xytext=(4, -10))  # fmt: skip
    ax.loglog(n, [ms[0] * x / n[0] for x in n], ":", color="grey", label="linear in N")
    ax.axhline(50, color="tab:green", lw=0.8, ls="--", label="20 steps/s (N = 100 target)")
    ax.axhline(1000, color="tab:red", lw=0.8, ls="--", label="1 step/s (N = 1000 target)")
    ax.set_xlabel("followers N (agents packed, see labels: processes)")
    ax.set_ylabel("ms per step")
    ax2 = ax.twinx()
    ax2.plot(n, mem, "s--", color="tab:purple", label="peak memory (GiB, right)")
    ax2.set_ylabel("peak memory, sum of RSS (GiB)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")
    ax.set_title("testudo run: lockstep over Zenoh, 2 shared cores", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)


if __name__ == "__main__":
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/figures/scale.png")
    plot(measure(), target)
    print(f"wrote {target}")
