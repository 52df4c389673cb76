"""The wire: Zenoh sessions, the roles of a run (proxy, clock, recorder, agent host), MCAP.

Layer 4 of testudo (see the README's layout): it drives the maths of testudo.agents over Zenoh
and imports nothing from analysis, the dashboard or the CLI. The re-exports are the light,
shared pieces; import each role from its module (a role imports only what it uses: start-up
time):

- names (testudo.logformat.names, re-exported): every key, MCAP topic and dashboard node, and
  each stream's message type;
- session: Zenoh configs (loopback, no scouting) and reliable blocking publishers;
- proxy: the only path between agents (proxy_realtime: in real time; proxy_factory: either one;
  proxy_records: its records); guard: what the proxy accepts; hub: the run's router (security,
  the scenario served, a hosted proxy); clock: lockstep and pace; recorder, simulated: run.mcap
  (written by testudo.logformat.mcap_log); agent_host: agents over Zenoh; role: what every
  process shares; security: per-run credentials and access control; tls: certificates across
  machines; handoff: the queue from Zenoh's callbacks to a role's loop (not SimpleQueue: see
  there).
"""

from testudo.logformat import names as names
from testudo.network.session import Endpoints as Endpoints
from testudo.network.session import open_session as open_session
from testudo.network.session import reliable_publisher as reliable_publisher
