"""Will a run fit in memory? An estimate before anything large is allocated.

The memory of a simulation is dominated by its matrices (with the banded backend each
``2 · n_blocks · b² · 8`` bytes: the stiffness, its factorisation, the dynamic
matrices, the finite-strain tangent; with the sparse one the pattern's values and the
host factorisations) and by the saved outputs (displacements and
multipliers at every save time, held twice: while the solve fills them and as the
result). A quasi-static run holds the saves twice plus about two bands, a dynamic one
plus about five (XLA's ``memory_analysis`` tells); the estimate takes 8 bands (12 at
finite strain), so that it errs high. What else the process needs grows with the
number of elements rather than with the matrices: the compiled program with the mesh's
index arrays in it, its compilation, the element-level buffers outside XLA's own
accounting and the host copies of the sparse backends. The estimate counts it as
``ELEMENT_COPIES`` (``ELEMENT_COPIES_FINITE`` at finite strain) copies of the element
matrices, (n_elements · (nodes per element · d)²) float64 entries, the factor the peak
resident memory of runs on boxes of up to 60,000 nodes called for.

Before the mesh is assembled the band width is not known; :func:`check_mesh` guesses
it from the node count (a front of ``d · n^((d-1)/d)`` dofs, what a reverse
Cuthill-McKee ordering gives on a square grid) to refuse, before minutes of
assembly, meshes whose stiffness and factorisation alone cannot fit; with the sparse
backend (pypardiso) installed, which "auto" takes for large meshes, the smaller of the
banded need and a lower bound of the sparse one (:func:`sparse_bytes`), and with the
iterative one (pyamg), which "auto" takes where a direct factor does not fit, of its
need too (:func:`iterative_bytes`).
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np

__all__ = [
    "ResourceError",
    "available_memory",
    "estimate_bytes",
    "check_memory",
    "check_mesh",
    "sparse_bytes",
    "iterative_bytes",
]

BANDS = 8
BANDS_FINITE = 12
ELEMENT_COPIES = 10
ELEMENT_COPIES_FINITE = 20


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


def estimate_bytes(
    n_dof: int,
    matrix_bytes: int,
    n_save: int,
    *,
    finite: bool = False,
    fixed_bytes: int = 0,
    element_entries: int = 0,
) -> dict[str, int]:
    """The parts of the estimate (bytes): ``band`` (one matrix in the backend's form,
    ``matrix_bytes``), ``bands`` (all of them, plus ``fixed_bytes`` such as host
    factorisations), ``saves`` (the outputs, held twice), ``elements`` (what grows
    with the element count, from ``element_entries``, the entries of all element
    matrices) and ``total``."""
    band = int(matrix_bytes)
    bands = (BANDS_FINITE if finite else BANDS) * band + int(fixed_bytes)
    saves = 2 * n_save * n_dof * 8 * 2
    elements = (ELEMENT_COPIES_FINITE if finite else ELEMENT_COPIES) * int(element_entries) * 8
    return {"band": band, "bands": bands, "saves": saves, "elements": elements, "total": bands + saves + elements}


def _gb(x: float) -> str:
    return f"{x / 1e9:.3g} GB"


def check_memory(est: dict[str, int], n_dof: int, n_save: int) -> dict[str, int]:
    """The estimate ``est`` (:func:`estimate_bytes` of a run of ``n_dof`` dofs and
    ``n_save`` save times); :class:`ResourceError` with it when it exceeds the memory
    available."""
    avail = available_memory()
    if avail is not None and est["total"] > avail:
        raise ResourceError(
            f"this run needs about {_gb(est['total'])} of memory, the machine has {_gb(avail)} available: "
            f"matrices {_gb(est['bands'])} ({n_dof:,} dofs), element-level buffers {_gb(est['elements'])}, "
            f"saved outputs {_gb(est['saves'])} ({n_save:,} save times). Use a coarser mesh or fewer save times "
            "([output] n_save or times)"
        )
    return est


def _assembly_pattern_bytes(n_nodes: int, dim: int) -> int:
    # the element-level COO assembly and the pattern's arrays (see sparse_bytes)
    n_dof = n_nodes * dim
    per_element = ((dim + 1) * dim) ** 2
    assembly = (2 if dim == 2 else 6) * n_nodes * per_element * 5 * 8
    pattern = n_dof * (14 if dim == 2 else 42) * (12 + dim) * 8
    return int(assembly + pattern)


def sparse_bytes(n_nodes: int, dim: int) -> int:
    """A lower bound of the memory the sparse backend needs before its first solve
    (bytes): the element-level assembly (one COO entry per element-matrix entry, with
    its row, column and three values; ~2 triangles or ~6 tetrahedra per node), the
    pattern's arrays (~14 or ~42 entries per dof), and one factorisation with a
    nested-dissection fill of ~6 n log₂ n (2D) or ~20 n^(4/3) (3D) entries, n the dofs
    (upper bounds of PARDISO's counts on rectangles and boxes of 10³-10⁵ dofs)."""
    n_dof = n_nodes * dim
    fill = 6 * n_dof * max(np.log2(max(n_dof, 2)), 1.0) if dim == 2 else 20 * n_dof ** (4 / 3)
    return int(_assembly_pattern_bytes(n_nodes, dim) + 2 * 8 * fill)


def iterative_bytes(n_nodes: int, dim: int) -> int:
    """A lower bound of the memory the iterative backend needs before its first solve
    (bytes): the assembly and the pattern as in :func:`sparse_bytes`, and one multigrid
    hierarchy (about twice the pattern's values) instead of a factorisation."""
    n_dof = n_nodes * dim
    return int(_assembly_pattern_bytes(n_nodes, dim) + 2 * n_dof * (14 if dim == 2 else 42) * 8)


def check_mesh(n_nodes: int, dim: int) -> None:
    """Refuse, before assembly, a mesh whose matrices alone cannot fit (see the module
    docstring for the guess of the band width; with pypardiso or pyamg installed, the
    smallest of the banded and the sparse or iterative need, :func:`sparse_bytes`,
    :func:`iterative_bytes`)."""
    n_dof = n_nodes * dim
    front = max(dim, int(dim * n_nodes ** ((dim - 1) / dim)))
    need = 2 * (2 * max(1, n_dof // front) * front * front * 8)  # the stiffness and its factor
    sparse = importlib.util.find_spec("pypardiso") is not None
    what = f"for its banded matrices (band ~{front} dofs wide)"
    if sparse and (sparse_need := sparse_bytes(n_nodes, dim)) < need:
        need, what = sparse_need, "for its assembly and a sparse factorisation"
    iterative = importlib.util.find_spec("pyamg") is not None
    if iterative and (iterative_need := iterative_bytes(n_nodes, dim)) < need:
        need, what = iterative_need, "for its assembly and a multigrid hierarchy"
    avail = available_memory()
    if avail is not None and need > avail:
        hint = "" if iterative else ", or install the iterative backend (pip install -e '.[iterative]')"
        raise ResourceError(
            f"a mesh of {n_nodes:,} nodes needs at least {_gb(need)} {what}, the machine has "
            f"{_gb(avail)} available: use a coarser mesh{hint}"
        )
