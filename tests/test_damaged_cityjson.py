"""Issue 18: random structural damage to CityJSON input never gives a traceback.

Over ≥ 1,000 generated documents per command (`validate`, `generate --method procedural`,
`evaluate`), each run in-process as the command line runs it: exit 0 with schema-valid output,
1 with findings, or 2 with one line naming the file; the output is schema-valid wherever the
damaged input still is (what we pass through untouched, such as attributes, stays as the
input has it). The documents are the Osaka sample with
one node replaced by a value of a wrong type or depth, a key dropped, or a number made
non-finite or huge.
"""

from __future__ import annotations

import copy
import json
import math
import traceback
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cityweaver.cli import main
from cityweaver.io.cityjson.schema import validate_file

SAMPLE = Path(__file__).resolve().parent.parent / "data" / "samples" / "osaka_51357382.city.json"
BASE = json.loads(SAMPLE.read_text())
# one building keeps each run short; the damage lands anywhere in it
BASE["CityObjects"] = dict(list(BASE["CityObjects"].items())[:1])

WRONG = st.sampled_from([None, True, 0, -1, 3, 1.5, 10**20, -(10**20), 1e308, math.nan,
                         math.inf, "", "3", "x", [], [[]], [[[[[[0]]]]]], {}, {"a": 1}])


def _paths(node: Any, here: tuple = ()) -> list[tuple]:
    out = [here]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*here, k))
    elif isinstance(node, list):
        for i, v in enumerate(node[:4]):  # the first few items: deep enough, not all vertices
            out += _paths(v, (*here, i))
    return out


PATHS = [p for p in _paths(BASE) if p]


@st.composite
def damaged(draw) -> dict:
    doc = copy.deepcopy(BASE)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS))
        parent = doc
        try:
            for key in path[:-1]:
                parent = parent[key]
            how = draw(st.sampled_from(["replace", "replace", "drop", "wrap"]))
            if how == "replace":
                parent[path[-1]] = draw(WRONG)
            elif how == "drop" and isinstance(parent, dict):
                del parent[path[-1]]
            elif how == "wrap":
                parent[path[-1]] = [parent[path[-1]]]
        except (KeyError, IndexError, TypeError):
            continue  # an earlier damage removed this path
    return doc


def _args(command: str, src: Path, out: Path) -> list[str]:
    return {"validate": ["validate", str(src), "-o", str(out)],
            "generate": ["generate", str(src), "--method", "procedural", "-o", str(out), "-q"],
            "evaluate": ["evaluate", str(SAMPLE), str(src), "--json", str(out)]}[command]


@pytest.mark.parametrize("command", ["validate", "generate", "evaluate"])
def test_damaged_cityjson_never_gives_a_traceback(command, tmp_path_factory):
    folder = tmp_path_factory.mktemp(command)
    src, out = folder / "damaged.city.json", folder / "out.json"
    runner = CliRunner()
    seen = {0: 0, 1: 0, 2: 0}

    @given(damaged())
    @settings(max_examples=1000, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    def run(doc: dict) -> None:
        src.write_text(json.dumps(doc))  # NaN/Infinity become the non-JSON tokens as a user's
        out.unlink(missing_ok=True)
        res = runner.invoke(main, _args(command, src, out))
        assert res.exception is None or isinstance(res.exception, SystemExit), \
            "".join(traceback.format_exception(*res.exc_info)[-6:])
        assert res.exit_code in (0, 1, 2), res.output
        seen[res.exit_code] += 1
        if res.exit_code == 2:
            lines = [ln for ln in res.output.splitlines() if ln.startswith("cityweaver: error:")]
            assert len(lines) == 1, res.output
            assert not out.exists()
        elif command != "evaluate" and validate_file(src) == []:
            # damage the schema allows must not make the output invalid (damage it forbids,
            # in a part we pass through untouched, such as an attribute, stays the input's)
            assert validate_file(out) == [], res.output

    run()
    assert sum(seen.values()) >= 1000 and seen[2] > 0, seen
