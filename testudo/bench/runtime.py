"""Figures of the Zenoh runtime (issue 6), filled in by the runtime's owner.

Each function returns a :class:`testudo.bench.figures.Figure` with its baseline measured in the
same bench run, or None while the part it measures is not built. Use ``ctx.quick`` to keep the
quick mode under a minute and ``ctx.cache`` to share one measurement between keys.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from testudo.bench.figures import Context, Figure


def lockstep_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s of `testudo run` (7 agents, proxy and recorder, no dashboard); baseline: the bare
    Zenoh chain with the same number of sequential hops per step."""
    return None


def bare_chain_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s of a direct peer-to-peer Zenoh chain making the lockstep run's hops per step."""
    return None


def lockstep_ratio_to_bare_chain(ctx: Context) -> Figure | None:
    """lockstep_steps_per_s / bare_chain_steps_per_s (target >= 1/5, aiming for 1/3)."""
    return None


def n100_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s with N = 100 followers end to end (target >= 20), peak memory in the note."""
    return None


def n1000_steps_per_s(ctx: Context) -> Figure | None:
    """Steps/s with N = 1000 followers end to end (target >= 1), peak memory in the note."""
    return None


def recorder_msgs_per_s(ctx: Context) -> Figure | None:
    """Messages/s the MCAP recorder keeps up with (target >= 50,000) against a bare subscriber."""
    return None


def recorder_lost(ctx: Context) -> Figure | None:
    """Messages published but not in the recording at that rate (target 0)."""
    return None


def proxy_added_latency_us_p50(ctx: Context) -> Figure | None:
    """Median per-hop latency through the attack proxy minus a direct publication's."""
    return None


def proxy_added_latency_us_p99(ctx: Context) -> Figure | None:
    """99th percentile of the same."""
    return None
