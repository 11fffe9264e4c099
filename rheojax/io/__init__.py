"""Files: scenario and experiment files, data files, simulation output, run folders.

- the TOML reader: scenario and experiment files, every key (:func:`load_scenario`,
  :func:`load_experiment`, :func:`toml_reference`), sweep files (:func:`load_sweep`);
- experiments and the force and marker CSV formats (:class:`Experiment`), a
  recovery travel as shape data (:class:`Recovery`);
- result arrays and ParaView series (:func:`write_result_npz`, :func:`write_vtu_series`);
- output folders and their manifests (:class:`RunFolder`).
"""

from __future__ import annotations

from ..sim._errors import ScenarioError
from ._experiment import (
    DataError,
    Experiment,
    Markers,
    Recovery,
    locate,
    read_force_csv,
    read_markers_csv,
    recovery_from_travel,
    write_experiment,
    write_force_csv,
    write_table_csv,
)
from ._keys import toml_reference
from ._output import write_result_npz, write_vtu_series
from ._runfolder import OutputFolderError, RunFolder
from ._schema import ScenarioFile, load_experiment, load_scenario, parse_scenario
from ._sweepfile import SweepFile, load_sweep

__all__ = [
    "ScenarioFile",
    "load_scenario",
    "parse_scenario",
    "load_experiment",
    "load_sweep",
    "SweepFile",
    "toml_reference",
    "ScenarioError",
    "Experiment",
    "Markers",
    "Recovery",
    "recovery_from_travel",
    "DataError",
    "read_force_csv",
    "read_markers_csv",
    "write_force_csv",
    "write_table_csv",
    "write_experiment",
    "locate",
    "write_result_npz",
    "write_vtu_series",
    "RunFolder",
    "OutputFolderError",
]
