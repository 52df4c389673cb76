"""Shared fixtures: the shipped scenarios, and a hub with two client sessions."""

from __future__ import annotations

from pathlib import Path

import pytest
from legacy_reader import assert_reads_alike

from testudo.network.session import Endpoints, free_port, open_session

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


@pytest.fixture(autouse=True)
def _records_read_alike(request):
    """Every record a test leaves in its tmp_path reads the same with the streamed reader as
    with the reader before it (tests/legacy_reader.py): each file alone, and each folder of
    several segments of one stem as one run."""
    tmp = request.getfixturevalue("tmp_path") if "tmp_path" in request.fixturenames else None
    yield
    if tmp is None:
        return
    files = sorted(tmp.rglob("*.mcap"))
    for f in files:
        assert_reads_alike(f, analysis=False)
    for folder in sorted({f.parent for f in files}):
        if len(list(folder.glob("*.mcap"))) > 1:
            assert_reads_alike(folder, analysis=False)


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
