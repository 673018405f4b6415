"""docs/mission-states.md is the supervisor's table, generated; the README's state line agrees.

Regenerate the file after changing the table:
``python -m flightd.vehicle.supervisor > docs/mission-states.md``
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

from flightd.vehicle import mission as ms
from flightd.vehicle import supervisor as sv

ROOT = Path(__file__).resolve().parents[1]


def test_committed_table_is_the_generated_one():
    committed = (ROOT / "docs" / "mission-states.md").read_text(encoding="utf-8")
    assert committed == sv.table_markdown(), (
        "docs/mission-states.md is stale: regenerate it (see this module)"
    )


def test_readme_state_line_follows_the_table():
    """The README's chain of states (`a → b → ...`) is a path the table can take, and it names
    the states a flight goes through, failsafe and passive."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    para = next(p for p in text.split("\n\n") if p.startswith("Mission states"))
    chain_text = para[para.index("`") : para.index("`,")]
    names = re.findall(r"[a-z_]+", re.sub(r"\([^)]*\)", "", chain_text))
    assert names[0] == ms.CONNECT and names[-1] == ms.LANDED, names
    allowed = sv.allowed_transitions()
    for a, b in itertools.pairwise(names):
        if (a, b) == (ms.TRACK, ms.HOLD):  # written `track ⇄ hold`
            assert ms.TRACK in allowed[ms.HOLD]
        assert b in allowed[a], (a, b)
    assert f"`{ms.FAILSAFE}`" in para and f"`{ms.PASSIVE}`" in para
    assert "docs/mission-states.md" in para
