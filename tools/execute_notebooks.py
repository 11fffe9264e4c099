"""Run the example notebooks top to bottom and store their outputs in the files, so that
the documentation site shows them as run (mkdocs-jupyter renders them without running
them). Run it after changing a notebook's generator (``notebooks/make_*.py``) or the
code the notebooks show:

    python notebooks/make_notebook.py && python notebooks/make_identification_notebook.py
    python tools/execute_notebooks.py            # or name notebooks to run
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import nbclient
import nbformat

ROOT = Path(__file__).resolve().parents[1]


def execute(path: Path) -> float:
    """Execute ``path`` in its folder and write it back with its outputs; seconds taken."""
    nb = nbformat.read(path, as_version=4)
    t0 = time.perf_counter()
    nbclient.NotebookClient(
        nb, timeout=1800, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    ).execute()
    for cell in nb.cells:  # no run-to-run noise in the stored file
        cell.get("metadata", {}).pop("execution", None)
    nbformat.write(nb, path)
    return time.perf_counter() - t0


def main(argv: list[str]) -> int:
    paths = [Path(a) for a in argv] or sorted((ROOT / "notebooks").glob("*.ipynb"))
    for p in paths:
        print(f"{p}: {execute(p):.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
