"""Will a run fit in memory? An estimate before anything large is allocated.

The memory of a simulation is dominated by the block-banded matrices (each
``2 · n_blocks · b² · 8`` bytes: the stiffness, its factorisation, the dynamic
matrices, the finite-strain tangent) and by the saved outputs (displacements and
multipliers at every save time, held twice: while the solve fills them and as the
result). A quasi-static run holds the saves twice plus about two bands, a dynamic one
plus about five (XLA's ``memory_analysis`` tells); the estimate takes 8 bands (12 at
finite strain), so that it errs high.

Before the mesh is assembled the band width is not known; :func:`check_mesh` guesses
it from the node count (a front of ``d · n^((d-1)/d)`` dofs, what a reverse
Cuthill-McKee ordering gives on a square grid) to refuse, before minutes of
assembly, meshes whose stiffness and factorisation alone cannot fit.
"""

from __future__ import annotations

import os

__all__ = ["ResourceError", "available_memory", "estimate_bytes", "check_memory", "check_mesh"]

BANDS = 8
BANDS_FINITE = 12


class ResourceError(MemoryError):
    """A run would need more memory than the machine has."""


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux: MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def estimate_bytes(n_dof: int, n_blocks: int, block: int, n_save: int, *, finite: bool = False) -> dict[str, int]:
    """The parts of the estimate (bytes): ``band`` (one banded matrix), ``bands`` (all of
    them), ``saves`` (the outputs, held twice) and ``total``."""
    band = 2 * n_blocks * block * block * 8
    bands = (BANDS_FINITE if finite else BANDS) * band
    saves = 2 * n_save * n_dof * 8 * 2
    return {"band": band, "bands": bands, "saves": saves, "total": bands + saves}


def _gb(x: float) -> str:
    return f"{x / 1e9:.3g} GB"


def check_memory(n_dof: int, n_blocks: int, block: int, n_save: int, *, finite: bool = False) -> dict[str, int]:
    """The estimate; :class:`ResourceError` with it when it exceeds the memory available."""
    est = estimate_bytes(n_dof, n_blocks, block, n_save, finite=finite)
    avail = available_memory()
    if avail is not None and est["total"] > avail:
        raise ResourceError(
            f"this run needs about {_gb(est['total'])} of memory, the machine has {_gb(avail)} available: "
            f"banded matrices {_gb(est['bands'])} ({n_dof:,} dofs, band {block} wide), saved outputs "
            f"{_gb(est['saves'])} ({n_save:,} save times). Use a coarser mesh or fewer save times "
            "([output] n_save or times)"
        )
    return est


def check_mesh(n_nodes: int, dim: int) -> None:
    """Refuse, before assembly, a mesh whose matrices alone cannot fit (see the module
    docstring for the guess of the band width)."""
    n_dof = n_nodes * dim
    front = max(dim, int(dim * n_nodes ** ((dim - 1) / dim)))
    need = 2 * estimate_bytes(n_dof, max(1, n_dof // front), front, 0)["band"]  # the stiffness and its factor
    avail = available_memory()
    if avail is not None and need > avail:
        raise ResourceError(
            f"a mesh of {n_nodes:,} nodes needs at least {_gb(need)} for its banded matrices "
            f"(band ~{front} dofs wide), the machine has {_gb(avail)} available: use a coarser mesh"
        )
