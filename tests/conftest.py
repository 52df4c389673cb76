"""Shared fixtures: the shipped scenarios, and a hub with two client sessions."""

from __future__ import annotations

from pathlib import Path

import pytest

from testudo.network.session import Endpoints, free_port, open_session

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


@pytest.fixture
def scenario_dir() -> Path:
    return SCENARIOS


@pytest.fixture
def hub_clients():
    """Two client sessions of a router of their own on a fresh loopback port."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = open_session(Endpoints(listen=(ep,), mode="router"))
    clients = [open_session(Endpoints(connect=(ep,))) for _ in range(2)]
    yield clients
    for s in [*clients, hub]:
        s.close()
