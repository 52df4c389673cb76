"""Every random stream of testudo has its own spawn-key tag, and every generator comes from
testudo.agents.noise.stream (one seed: independent streams per tag and key)."""

from __future__ import annotations

import re

import numpy as np
from conftest import ROOT

from testudo.agents.noise import Stream, stream

EXPECTED = {
    "NOISE": 0,
    "ATTACK": 1,
    "LINK": 2,
    "RESTART": 3,
    "FAST": 4,
    "GROWTH": 5,
    "FLEET": 6,
    "MARKOV": 7,
    "BUDGET": 8,
    "DELAY": 9,
    "INJECT": 10,
    "CONTROLLER": 11,
    "THEORY": 12,
    "LATENCY": 13,
    "PLUGIN": 15,
}


def test_the_tags_are_these_and_distinct():
    assert {s.name: s.value for s in Stream} == EXPECTED
    assert len(set(EXPECTED.values())) == len(EXPECTED)


def test_equal_keys_under_different_tags_give_different_numbers():
    draws = {tag: stream(tag, 7, 0, 1).random(4).tolist() for tag in Stream}
    assert len({tuple(v) for v in draws.values()}) == len(Stream)
    np.testing.assert_array_equal(stream(Stream.NOISE, 7, 0, 1).random(4), draws[Stream.NOISE])


def test_no_generator_is_made_outside_noise_py():
    pattern = re.compile(r"default_rng\(|SeedSequence\(|np\.random\.(seed|rand|randn|normal)\(")
    offenders = []
    for folder in ("agents", "network", "analysis", "dashboard", "testudo"):
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "noise.py" and folder == "agents":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line):
                    offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert offenders == []
