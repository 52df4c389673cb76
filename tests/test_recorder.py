"""The recorder's copies: what is written once, and what is written as often as it comes."""

from __future__ import annotations

import pytest
from mcap.reader import make_reader
from test_faults import wait_for

from testudo.logformat import names
from testudo.model.messages import Rejected, State, encode
from testudo.model.scenario import load_scenario
from testudo.network.reconnect import RESEND
from testudo.network.recorder import Recorder
from testudo.network.session import reliable_publisher

pytestmark = pytest.mark.zenoh
RUN = "rec1"


def test_the_same_step_twice_is_written_once_other_streams_as_often_as_they_come(
    hub_clients, scenario_dir, tmp_path
) -> None:
    sc = load_scenario(scenario_dir / "paper-example-1.toml")
    rec_session, me = hub_clients
    rec = Recorder(rec_session, RUN, sc, tmp_path / "run.mcap")
    state_key, rejected_key = names.state(RUN, 1), names.rejected(RUN)
    pubs = {k: reliable_publisher(me, k) for k in (state_key, rejected_key)}
    wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 10, "recorder")
    x = [0.5] * sc.dynamics.n
    step0 = encode(State(step=0, agent=1, x=x, z=x, x_hat=x, u=[0.0] * sc.dynamics.m))
    step1 = encode(State(step=1, agent=1, x=x, z=x, x_hat=x, u=[0.0] * sc.dynamics.m))
    bad = encode(Rejected(3, "schema", names.packet(RUN, 2), "x_hat: expected a list of 4"))
    pubs[state_key].put(step0)
    pubs[state_key].put(step0)  # a restarted proxy's step again: not marked, still a copy
    pubs[state_key].put(step0, attachment=RESEND)
    pubs[state_key].put(step1)
    pubs[rejected_key].put(bad)
    pubs[rejected_key].put(bad)  # the same refusal twice is two refusals
    pubs[rejected_key].put(bad, attachment=RESEND)  # put again after a hub's return: a copy
    wait_for(lambda: rec.log.count + rec.copies >= 7, 10, "7 messages")
    assert rec.finish(drain=5.0) == 4
    assert rec.copies == 3
    with open(tmp_path / "run.mcap", "rb") as f:
        got = [(c.topic, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert [d for t, d in got if t == state_key] == [step0, step1]
    assert [d for t, d in got if t == rejected_key] == [bad, bad]
