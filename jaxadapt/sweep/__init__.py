"""Batch Monte-Carlo robustness sweeps (docs/sweeps.md): sweep files, the sharded
chunk runner, the resumable store, summaries and plots."""

from .report import summarise as summarise
from .report import wilson as wilson
from .runner import Runner as Runner
from .runner import rollout_row as rollout_row
from .runner import run_sweep as run_sweep
from .samplers import Sample as Sample
from .samplers import Sampler as Sampler
from .samplers import draw as draw
from .samplers import draw_batch as draw_batch
from .spec import Case as Case
from .spec import SweepSpec as SweepSpec
from .spec import controller_design as controller_design
from .spec import from_spec_dict as from_spec_dict
from .spec import load_spec as load_spec
from .spec import sample_scenario_toml as sample_scenario_toml
from .store import ResumeError as ResumeError
from .store import Store as Store
from .store import read_table as read_table
