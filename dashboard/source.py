"""Where the dashboard gets its scenario: a file, or the run's queryable (names.scenario_key)."""

from __future__ import annotations

import json
import time

import zenoh

from network import names
from testudo.errors import UserError
from testudo.scenario import Scenario, parse_scenario


def _text_of(payload: bytes) -> str:
    """The TOML text of a reply: raw TOML, or a JSON object carrying it under "toml"."""
    text = payload.decode("utf-8")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError:
        return text
    if isinstance(obj, dict) and isinstance(obj.get("toml"), str):
        return obj["toml"]
    return text


def fetch_scenario(session: zenoh.Session, run_id: str, *, timeout: float = 20.0) -> Scenario:
    """Ask the run for its scenario, retrying until `timeout` s; raises UserError if none came."""
    key = names.scenario_key(run_id)
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        for reply in session.get(key, timeout=max(0.1, min(2.0, left))):
            if reply.ok is not None:
                return parse_scenario(_text_of(reply.ok.payload.to_bytes()), f"zenoh:{key}")
        if time.monotonic() >= deadline:
            raise UserError(
                f"no scenario from run {run_id!r} ({key} did not answer in {timeout:g} s); "
                "pass --scenario FILE"
            )
        time.sleep(0.2)  # poll interval between queries, not synchronisation
