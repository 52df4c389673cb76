"""The wire: Zenoh sessions, the roles of a run (proxy, clock, recorder, agent host), MCAP.

Layer 3 of testudo: it drives the maths of testudo.agents over Zenoh and imports nothing from
analysis, the dashboard or the CLI. The re-exports are the light, shared pieces; import each
role from its module (a role imports only what it uses: start-up time):

- names: every key, MCAP topic and dashboard node, and each stream's message type;
- session: Zenoh configs (loopback, no scouting) and reliable blocking publishers;
- proxy: the only path between agents; guard: what the proxy accepts; clock: lockstep and
  pace; recorder, mcap_log, simulated: run.mcap; agent_host: agents over Zenoh; role: what
  every process shares; security: per-run credentials, access control, TLS; handoff: the
  queue from Zenoh's callbacks to a role's loop (not SimpleQueue: see there).
"""

from testudo.logformat import names as names
from testudo.network.session import Endpoints as Endpoints
from testudo.network.session import open_session as open_session
from testudo.network.session import reliable_publisher as reliable_publisher
