"""Each file kind's loader raises its own ConfigError subclass, with the field named."""

import pytest

from jaxadapt.errors import ConfigError, ResumeError, ScenarioError, SweepFileError, TuneFileError
from jaxadapt.scenario import from_dict
from jaxadapt.sweep import from_spec_dict
from jaxadapt.tune.config import from_dict as tune_from_dict


@pytest.mark.parametrize(
    "load,raw,kind,words",
    [
        (from_dict, {"plant": {"L1": -1.0}}, ScenarioError, "[plant] L1: must be positive"),
        (from_spec_dict, {"sweep": {"n": 0}}, SweepFileError, "[sweep] n: must be positive"),
        # a nested scenario's error leaves the sweep loader as the sweep file's
        (from_spec_dict, {"sweep": {"n": 2}, "scenario": {"plant": {"M2": 0.0}}}, SweepFileError, "[plant] M2"),
        (tune_from_dict, {"problem": {"base": "nowhere.toml"}}, TuneFileError, "[problem] base"),
    ],
)
def test_loader_raises_its_file_kind(load, raw, kind, words):
    with pytest.raises(kind) as e:
        load(raw)
    assert words in str(e.value) and isinstance(e.value, ConfigError)


def test_kinds_are_siblings():
    """A resume or checkpoint refusal is not a scenario error (it was, before)."""
    assert not issubclass(ResumeError, ScenarioError)
    assert not issubclass(SweepFileError, ScenarioError) and not issubclass(TuneFileError, ScenarioError)
