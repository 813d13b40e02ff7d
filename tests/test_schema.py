"""The file models (jaxadapt/schema.py): the JSON Schemas in docs/schema/ are what the
code generates, every shipped file is valid under its model, bad ones are refused
naming the field, and every plant kind's [plant] table is checked from its declaration.
(jsonschema is not a dependency: the pydantic models the schemas come from validate.)"""

import json
import re
import tomllib
from pathlib import Path

import pytest
from pydantic import ValidationError

from jaxadapt.errors import ScenarioError, SweepFileError, TuneFileError
from jaxadapt.scenario import ScenarioFile, from_dict
from jaxadapt.schema import config_error, json_schemas, parse
from jaxadapt.sweep.spec import SweepFile
from jaxadapt.tune.config import TuneFile

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = [
    *((ScenarioFile, p) for p in sorted((ROOT / "jaxadapt" / "scenarios").glob("*.toml"))),
    *((TuneFile if p.name.startswith("tune") else SweepFile, p) for p in sorted((ROOT / "sweeps").glob("*.toml"))),
]


@pytest.mark.parametrize("kind", ["scenario", "sweep", "tune"])
def test_docs_schema_is_current(kind):
    """Regenerate with `jaxadapt.schema.write_json_schemas("docs/schema")`."""
    path = ROOT / "docs" / "schema" / f"{kind}.schema.json"
    assert json.loads(path.read_text()) == json_schemas()[kind]


@pytest.mark.parametrize("model, path", SHIPPED, ids=[p.name for _, p in SHIPPED])
def test_shipped_files_are_valid(model, path):
    model.model_validate(tomllib.loads(path.read_text()))


@pytest.mark.parametrize(
    "model, raw, kind, message",
    [
        (ScenarioFile, {"controller": {"K0": -1.0}}, ScenarioError, "[controller] K0: must be positive, got -1.0"),
        (ScenarioFile, {"simulation": {"t1": float("inf")}}, ScenarioError, "[simulation] t1: must be finite, got inf"),
        (ScenarioFile, {"simulation": {"rtol": 1.0}}, ScenarioError, "[simulation] rtol: must be below 1.0"),
        (ScenarioFile, {"observer": {"foo": 1}}, ScenarioError, "[observer] foo: unknown key (known: A, C, G0,"),
        (ScenarioFile, {"bogus": {}}, ScenarioError, "unknown section [bogus] (known: plant, observer,"),
        (ScenarioFile, {"simulation": 3}, ScenarioError, "[simulation]: expected a table"),
        (ScenarioFile, {"simulation": {"solver": "euler"}}, ScenarioError, "[simulation] solver: must be one of"),
        (ScenarioFile, {"plant": {"kind": "pendulum"}}, ScenarioError, "[plant] kind: must be one of ['linear',"),
        (ScenarioFile, {"plant": {"G": [[1.0]]}}, ScenarioError, "[plant] G: not a key of plant kind 'two_link_arm'"),
        (SweepFile, {"sweep": {"seed": 1.5}}, SweepFileError, "[sweep] seed: expected an integer, got 1.5"),
        (SweepFile, {"sample": {"q0_low": ["pie", 0]}}, SweepFileError, "[sample] q0_low[0]: cannot read 'pie'"),
        (SweepFile, {"scenario": {"plant": {"L9": 1}}}, SweepFileError, "[scenario] [plant] L9: unknown key"),
        (
            SweepFile,
            {"cases": {"p": {"sample": {"percent": -1}}}},
            SweepFileError,
            "[cases.p.sample] (merged with [sample]) percent: must be non-negative",
        ),
        (TuneFile, {}, TuneFileError, "[problem] base: required (the base scenario file)"),
        (TuneFile, {"problem": {"base": "b.toml"}, "batch": {"resample": 1}}, TuneFileError, "[batch] resample"),
        (TuneFile, {"problem": {"base": "b.toml"}, "validate": {"sise": 1}}, TuneFileError, "[validate] sise: unknown"),
        (TuneFile, {"problem": {"base": "b.toml"}, "validate": {"rtol": 2.0}}, TuneFileError, "[validate] rtol: must"),
    ],
)
def test_bad_files_are_refused_naming_the_field(model, raw, kind, message):
    with pytest.raises(ValidationError) as e:
        model.model_validate(raw)
    error = config_error(e.value, model, kind)
    assert isinstance(error, kind) and str(error).startswith(message), str(error)
    with pytest.raises(kind, match=re.escape(message)):
        parse(model, raw, kind)


@pytest.mark.parametrize(
    "plant, message",
    [
        ({"L2": 0.0}, "[plant] L2: must be positive, got 0.0"),
        ({"qdot0": [0.0, 0.0, 0.0]}, "[plant] qdot0: expected shape (2,), got (3,)"),
        ({"kind": "three_link_arm", "M3": -1.0}, "[plant] M3: must be positive, got -1.0"),
        ({"kind": "three_link_arm", "q0": [0.1, 0.2]}, "[plant] q0: expected shape (3,), got (2,)"),
        ({"kind": "linear", "G": [[0.0, 0.0]] * 4, "B": [[1.0]]}, "[plant] B: expected shape (4, 2), got (1, 1)"),
        ({"kind": "linear", "G": "x", "B": [[1.0]]}, "[plant] G: expected a numeric array of shape (n, m), got 'x'"),
        ({"kind": "linear", "B": [[1.0, 0.0]] * 4}, "[plant] G: required for plant kind 'linear'"),
    ],
)
def test_every_plant_kind_checks_its_parameters(plant, message):
    with pytest.raises(ScenarioError) as e:
        from_dict({"plant": plant})
    assert str(e.value) == message
