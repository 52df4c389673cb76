"""The prose matches the code: every path and module that a docstring, a comment or a doc
names exists, and no issue number or date of the project's history stands in the source.

A path is named as in `testudo/logformat/names.py` (or without its `.py`), a module or a
definition as in `testudo.logformat.names.node` (or `network.proxy`, below the package).
"""

from __future__ import annotations

import importlib
import importlib.util
import io
import re
import tokenize
from pathlib import Path

from conftest import ROOT

TOP = ("agents", "network", "analysis", "dashboard", "scenarios", "testudo", "tests", "docs")
SOURCE = sorted(p for top in TOP for p in (ROOT / top).rglob("*.py"))
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PATH = re.compile(r"(?<![\w./<-])((?:" + "|".join(TOP) + r")/[\w/.-]*\w)")
MODULE = re.compile(
    r"(?<![\w./-])((?:testudo|agents|network|analysis|dashboard)\.[a-z_]\w*(?:\.[A-Za-z_]\w*)*)"
)
# Names in the prose that are not paths of the checkout: a placeholder, a user's own file, a
# shell brace expansion, a Zenoh key.
NOT_PATHS = {
    "testudo/frontend/commands/NAME.py",
    "scenarios/mine.toml",
    "scenarios/paper-example",
    "testudo/r/agent/4/inbox",
}
FILE_ENDINGS = ("py", "md", "toml", "json", "sh", "png")
HISTORY = re.compile(r"\b[Ii]ssues? #?[0-9]+|(?<![\w&])#[0-9]{2}\b|\b20[0-9]{2}-[0-9]{2}")


def prose(path: Path) -> list[tuple[int, str]]:
    """(first line, text) of every docstring and comment of a Python file, or the whole doc."""
    text = path.read_text()
    if path.suffix != ".py":
        return [(1, text)]
    return [
        (tok.start[0], tok.string)
        for tok in tokenize.generate_tokens(io.StringIO(text).readline)
        if tok.type == tokenize.COMMENT
        or (tok.type == tokenize.STRING and tok.string.lstrip("rbuRBU").startswith(('"""', "'''")))
    ]


def _path_exists(name: str) -> bool:
    """A file or folder of the checkout, a module without its `.py`, or a module's definition
    (`agents/delivery.inbox`)."""
    p = ROOT / name
    if name in NOT_PATHS or p.exists() or p.with_name(p.name + ".py").exists():
        return True
    module, _, attr = name.rpartition(".")
    return (
        module != ""
        and (ROOT / f"{module}.py").exists()
        and _module_exists(f"{module.replace('/', '.')}.{attr}".removeprefix("testudo."))
    )


def _module_exists(name: str) -> bool:
    """A dotted name under testudo (its first part may be left out) imports, its last parts
    being attributes of the module."""
    parts = name.split(".")
    parts = parts if parts[0] == "testudo" else ["testudo", *parts]
    if parts[-1] == "__main__":  # found, not run
        try:
            return importlib.util.find_spec(".".join(parts)) is not None
        except ImportError:
            return False
    for n in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:n]))
        except ImportError:
            continue
        for attr in parts[n:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def _named(pattern: re.Pattern, exists) -> list[str]:
    stale = []
    for path in [*SOURCE, *DOCS]:
        for line, text in prose(path):
            for m in pattern.finditer(text):
                name = m[1].rstrip(".")
                if pattern is MODULE and name.rsplit(".", 1)[-1] in FILE_ENDINGS:
                    continue  # a file name, checked as a path
                if not exists(name):
                    where = line + text.count("\n", 0, m.start())
                    stale.append(f"{path.relative_to(ROOT)}:{where}: {name}")
    return stale


def test_every_path_named_in_the_prose_exists():
    assert _named(PATH, _path_exists) == []


def test_every_module_named_in_the_prose_exists():
    assert _named(MODULE, _module_exists) == []


def test_the_checks_see_a_stale_name():
    assert not _path_exists("network/mcap_log") and _path_exists("testudo/logformat/mcap_log")
    assert not _module_exists("testudo.network.dos.AttackModel")
    assert _module_exists("testudo.agents.dos.AttackModel") and _module_exists("agents.dos")
    assert _module_exists("testudo.__main__") and not _module_exists("testudo.nowhere.__main__")
    assert HISTORY.search("as in issue" + " 12") and HISTORY.search("review of 2026" + "-12-15")


def test_no_issue_number_or_date_of_history_in_the_source():
    found = [
        f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
        for path in SOURCE
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if HISTORY.search(line)
    ]
    assert found == []
