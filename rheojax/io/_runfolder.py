"""The output folder of a command-line run, and its manifest.

Every run writes ``manifest.json`` beside its files: the command, when it ran,
whether it finished, and the files it wrote. A later run into the same folder first
removes the files the previous manifest lists, so the folder never mixes two runs;
a non-empty folder without a manifest (not written by rheojax) is refused unless
the user asks to write into it anyway. The folder is checked to be writable before
any work starts.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

__all__ = ["RunFolder", "OutputFolderError", "MANIFEST"]

MANIFEST = "manifest.json"


class OutputFolderError(OSError):
    """The output folder cannot be used (a file, not creatable, not writable, or holding
    files of something else)."""


class RunFolder:
    """An output folder prepared for one run (see the module docstring).

    Args:
        path: the folder (created with its parents).
        command: what is run, recorded in the manifest.
        overwrite: write into a non-empty folder that has no manifest.
    """

    def __init__(self, path: str | Path, command: str, *, overwrite: bool = False):
        self.path = Path(path)
        self.command = command
        self.files: list[str] = []
        self.removed: list[str] = []
        self._prepare(overwrite)

    def _prepare(self, overwrite: bool) -> None:
        p = self.path
        if p.exists() and not p.is_dir():
            raise OutputFolderError(f"--out {p} is a file, not a folder")
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputFolderError(f"--out {p} cannot be created: {e.strerror or e}") from None
        probe = p / f".rheojax-write-test-{os.getpid()}"
        try:
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise OutputFolderError(f"--out {p} is not writable: {e.strerror or e}") from None
        manifest = p / MANIFEST
        if manifest.exists():
            try:
                old = json.loads(manifest.read_text())
                listed = [str(f) for f in old["files"]]
            except (OSError, ValueError, KeyError, TypeError):
                raise OutputFolderError(
                    f"--out {p}: its {MANIFEST} is unreadable, so the previous run's files are unknown; "
                    "remove the folder or choose another"
                ) from None
            for name in listed:
                f = (p / name).resolve()
                if p.resolve() not in f.parents:
                    continue  # never outside the folder
                if f.is_dir():
                    shutil.rmtree(f)
                elif f.exists():
                    f.unlink()
                else:
                    continue
                self.removed.append(name)
            manifest.unlink()
        elif any(p.iterdir()) and not overwrite:
            raise OutputFolderError(
                f"--out {p} is not empty and holds no {MANIFEST} of an earlier rheojax run: choose an empty "
                "folder, or pass --overwrite to write into it anyway"
            )
        self._write(finished=False)

    def file(self, name: str) -> Path:
        """The path of an output ``name`` (relative), recorded in the manifest."""
        if name not in self.files:
            self.files.append(name)
            self._write(finished=False)  # a run that dies later still lists what it wrote
        return self.path / name

    def _write(self, finished: bool, **extra) -> None:
        doc = {
            "command": self.command,
            "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "finished": finished,
            "files": self.files,
            **extra,
        }
        (self.path / MANIFEST).write_text(json.dumps(doc, indent=2) + "\n")

    def finish(self, *, partial: bool = False, **extra: object) -> None:
        """Write the manifest of what the run wrote (``partial``: it was stopped)."""
        self._write(finished=not partial, partial=partial, **extra)
