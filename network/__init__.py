"""The wire: names, codec, Zenoh sessions, the DoS model and proxy, the clock, the recorder.

Import the modules directly (`from network import names`). Like `agents`, this package
re-exports nothing so that each runtime role imports only what it uses (start-up time).

- names: every key, MCAP topic and dashboard node; codec: JSON messages and their schemas;
- session: Zenoh configs (loopback, no scouting) and reliable blocking publishers;
- dos: the attack model; proxy: the only path between agents; guard: what the proxy accepts;
- clock: lockstep and pace; recorder, mcap_log: run.mcap; role: what every process shares;
- security: per-run credentials, access control, TLS.
"""
