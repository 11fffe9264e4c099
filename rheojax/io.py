"""Files: scenario and experiment files, data files, and simulation output.

One import for all of them; each lives in its own module:

- :mod:`rheojax.schema`: the TOML reader (scenario and experiment files, every key);
- :mod:`rheojax.experiment`: experiments, the force and marker CSV formats;
- :mod:`rheojax.output`: result arrays and ParaView series.
"""

from __future__ import annotations

from .experiment import (
    DataError,
    Experiment,
    Markers,
    locate,
    read_force_csv,
    read_markers_csv,
    write_experiment,
    write_force_csv,
)
from .output import write_result_npz, write_vtu_series
from .scenario import ScenarioError
from .schema import ScenarioFile, load_experiment, load_scenario, parse_scenario

__all__ = [
    "write_experiment",
    "locate",
    "write_vtu_series",
    "ScenarioFile",
    "load_scenario",
    "parse_scenario",
    "write_force_csv",
    "write_result_npz",
    "Markers",
    "Experiment",
    "load_experiment",
    "read_force_csv",
    "read_markers_csv",
    "DataError",
    "ScenarioError",
]
