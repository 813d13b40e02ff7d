"""A fuzzed schema (issue 9, 6): mutations of valid scenario, sweep and tune files
either load or are refused with a `ConfigError` that names the field. Loading
goes through the loaders the command line uses (`load`, `load_spec` and the
sweep's memory check, `load_problem`); a file that loads is valid input, and
running valid input is what the rest of the suite tests.

CI runs the "ci" hypothesis profile (a fixed, derandomised budget; conftest.py);
the full budget: `HYPOTHESIS_PROFILE=full pytest -n auto tests/test_fuzz.py`.
"""

import copy
import math
import re
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from jaxadapt.errors import ConfigError
from jaxadapt.reproduce import scenario_path
from jaxadapt.scenario import load, to_toml
from jaxadapt.sweep import load_spec
from jaxadapt.sweep.spec import check_sweep_memory
from jaxadapt.tune.config import load_problem

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "sweeps"

# ---------------------------------------------------------------- a TOML writer for any nested value


def _key(k: str) -> str:
    return '"' + k.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, str):
        return _key(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def dumps(raw: dict) -> str:
    """TOML for `raw`: every top-level entry as one line (tables inline)."""
    return "".join(f"{_key(k)} = {_value(v)}\n" for k, v in raw.items())


# ---------------------------------------------------------------- mutations

NUMBERS = [math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-300, -1.0, 0.0, -0, 2**63 - 1, -(2**63), 1e30, 0.5, 3]
OTHER_TYPES = ["x", "", True, [], {}, [[1.0, 2.0], [3.0]], {"a": 1}, ["pi/3", "-pi/2"]]


def _paths(node, prefix=()):
    """Every path to a table entry (a leaf, a list or a table) and to a list element."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield (*prefix, i)
            yield from _paths(v, (*prefix, i))


def _reshaped(v, how):
    if not isinstance(v, list) or not v:
        return [v] if how == "wrap" else v
    flat = [x for row in v for x in (row if isinstance(row, list) else [row])]
    return {
        "flatten": flat,
        "wrap": [v],
        "drop": v[1:],
        "append": v + [v[-1]],
        "transpose": [list(c) for c in zip(*v)] if all(isinstance(r, list) for r in v) else v[::-1],
        "ragged": [v[0]] + [r[:-1] if isinstance(r, list) else [r] for r in v[1:]],
    }[how]


@st.composite
def mutated(draw, raw: dict):
    """`raw` with one to three mutations: drop or rename a key, change a type,
    insert NaN/inf/huge/negative numbers, reshape a matrix."""
    raw = copy.deepcopy(raw)
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(raw))
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = raw
        for p in path[:-1]:
            parent = parent[p]
        last = path[-1]
        op = draw(st.sampled_from(["drop", "rename", "type", "number", "reshape"]))
        if op == "drop":
            del parent[last]
        elif op == "rename" and isinstance(last, str):
            parent[last + draw(st.sampled_from(["_", "x", "s", "2"]))] = parent.pop(last)
        elif op == "type":
            parent[last] = copy.deepcopy(draw(st.sampled_from(OTHER_TYPES)))  # never mutate the constants
        elif op == "number":
            parent[last] = draw(
                st.sampled_from(NUMBERS)
                | st.floats(allow_nan=True, allow_infinity=True)
                | st.integers(-(2**63), 2**63 - 1)
            )
        else:
            how = draw(st.sampled_from(["flatten", "wrap", "drop", "append", "transpose", "ragged"]))
            parent[last] = copy.deepcopy(_reshaped(parent[last], how))
    return raw


FIELD = re.compile(r"\[[A-Za-z_][\w.\- ]*\]|^[\w/.\-]+\.toml:")


def _check(load_fn, raw: dict, folder: Path):
    """Load `raw` as a file in `folder`: it loads, or the error names a field."""
    with tempfile.NamedTemporaryFile("w", suffix=".toml", dir=folder, delete=False) as f:
        f.write(dumps(raw))
    path = Path(f.name)
    try:
        load_fn(path)
    except ConfigError as e:
        msg = str(e)
        assert "\n" not in msg and FIELD.search(msg), f"no field named in {msg!r}"
    finally:
        path.unlink()


# ---------------------------------------------------------------- the three kinds of file

SCENARIO = tomllib.loads(to_toml(load(scenario_path("fig3_4_random_init")).config))
SCENARIO["observer"]["poles"] = [-3.0, -4.0, -5.0, -6.0]  # G0 and poles are alternatives: fuzz both
del SCENARIO["observer"]["G0"]
LINEAR = {
    "plant": {"kind": "linear", "G": [[0.5], [0.1]], "B": [[0.0], [1.0]], "x0": [1.0, 0.0]},
    "observer": {"A": [[0.0, 1.0], [-2.0, -3.0]], "C": [[1.0, 0.0]], "poles": [-2.0, -3.0]},
    "controller": {"A_m": [[-1.0, 0.0], [0.0, -2.0]], "K0": 1.0},
    "simulation": {"t1": 2.0, "save_dt": 0.1},
}


def test_unmutated_files_are_valid(tmp_path):
    """The fuzzer's starting points load (so every refusal below is the mutation's)."""
    for i, (fn, raw) in enumerate(
        [
            (load, SCENARIO),
            (load, LINEAR),
            (_sweep_loader, _shipped("perturb30", "sweep")),
            (_sweep_loader, _shipped("basin", "sweep")),
            (load_problem, _shipped("tune", "problem")),
        ]
    ):
        (tmp_path / f"{i}.toml").write_text(dumps(raw))
        fn(tmp_path / f"{i}.toml")


@pytest.mark.parametrize("base", [SCENARIO, LINEAR], ids=["arm", "linear"])
def test_mutated_scenarios_load_or_name_the_field(base):
    @given(mutated(base))
    def check(raw):
        _check(load, raw, Path(tempfile.gettempdir()))

    check()


def _sweep_loader(path):
    check_sweep_memory(load_spec(path), 2)


def _shipped(name: str, section: str) -> dict:
    """A shipped file, its base scenario's path made absolute (the copy lives elsewhere)."""
    raw = tomllib.loads((SWEEPS / f"{name}.toml").read_text())
    raw[section]["base"] = str((SWEEPS / raw[section]["base"]).resolve())
    return raw


@pytest.mark.parametrize("name", ["perturb30", "basin"])
def test_mutated_sweeps_load_or_name_the_field(name):
    @given(mutated(_shipped(name, "sweep")))
    def check(raw):
        _check(_sweep_loader, raw, Path(tempfile.gettempdir()))

    check()


def test_mutated_tune_files_load_or_name_the_field():
    @given(mutated(_shipped("tune", "problem")))
    def check(raw):
        _check(load_problem, raw, Path(tempfile.gettempdir()))

    check()
