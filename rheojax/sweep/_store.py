"""A folder of finished sweep chunks: ``chunk_NNNNNN.npz`` (the chunk's output leaves),
``structure.pkl`` (the outputs' pytree structure) and ``manifest.json`` (what sweep the
folder holds, which chunks are done, and what each run computed). Every file is written
to a temporary name and renamed, so an interrupted run leaves no half-written chunk."""

from __future__ import annotations

import json
import os
import pickle
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

__all__ = ["ChunkStore", "StoreError"]


class StoreError(ValueError):
    """The store folder holds another sweep, or is not a sweep store."""


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


class ChunkStore:
    """The finished chunks of one sweep (see the module docstring)."""

    def __init__(self, path: Path, manifest: dict):
        self.path, self.manifest = path, manifest

    @classmethod
    def open(cls, path: str | os.PathLike, *, key: str, n_members: int, chunk_size: int) -> ChunkStore:
        """Open (or start) the store of the sweep named ``key``; a folder that holds
        another sweep, or the same one cut into other chunks, is refused."""
        path = Path(path)
        mf = path / "manifest.json"
        want = {"key": key, "n_members": int(n_members), "chunk_size": int(chunk_size)}
        if mf.exists():
            try:
                manifest = json.loads(mf.read_text())
            except json.JSONDecodeError as e:
                raise StoreError(f"{mf}: not a sweep store's manifest ({e})") from None
            got = {k: manifest.get(k) for k in want}
            if got != want:
                what = "another sweep" if got["key"] != key else f"this sweep in chunks of {got['chunk_size']}"
                raise StoreError(
                    f"{path} holds {what} ({got['n_members']} members): give another store, or the same "
                    "arguments (chunk_size included) to resume it"
                )
            return cls(path, manifest)
        if path.exists() and any(path.iterdir()):
            raise StoreError(f"{path} is not empty and is not a sweep store")
        path.mkdir(parents=True, exist_ok=True)
        store = cls(path, {**want, "done": [], "runs": []})
        store._write_manifest()
        return store

    def done(self) -> list[int]:
        return sorted(int(k) for k in self.manifest["done"])

    def _file(self, k: int) -> Path:
        return self.path / f"chunk_{k:06d}.npz"

    def save(self, k: int, out: Any) -> None:
        leaves, tree = jax.tree_util.tree_flatten(out)
        if not (self.path / "structure.pkl").exists():
            _atomic_write(self.path / "structure.pkl", pickle.dumps(tree))
        tmp = self._file(k).with_suffix(".tmp.npz")
        arrays: dict[str, Any] = {f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)}
        np.savez(tmp, **arrays)
        os.replace(tmp, self._file(k))
        self.manifest["done"] = sorted(set(self.manifest["done"]) | {int(k)})
        self._write_manifest()

    def load(self, k: int) -> Any:
        tree = pickle.loads((self.path / "structure.pkl").read_bytes())
        with np.load(self._file(k)) as z:
            leaves = [z[f"leaf_{i}"] for i in range(len(z.files))]
        return jax.tree_util.tree_unflatten(tree, leaves)

    def record_run(self, computed: list[int]) -> None:
        """Note what this run computed (a rerun of an interrupted sweep computes only the rest)."""
        self.manifest["runs"].append({"at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "computed": sorted(computed)})
        self._write_manifest()

    def _write_manifest(self) -> None:
        _atomic_write(self.path / "manifest.json", json.dumps(self.manifest, indent=1).encode())
