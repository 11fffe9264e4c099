r"""The volumetric formulation of the P1 elements: per element, or averaged over nodes.

Linear triangles and tetrahedra *lock* when the material is nearly incompressible
(ν → 1/2): the volume of every element is then a constraint, there are about as many
elements as free dofs, and the body cannot deform (12 × 6 triangles of clay at
ν = 0.49999 give a plate force 800 times too large). The cure used here is the
averaged nodal volume (Bonet & Burton 1998, "A simple average nodal pressure
tetrahedral element for incompressible and nearly incompressible dynamic explicit
applications", Commun. Numer. Meth. Engng 14): the volume ratio that enters the
volumetric energy is averaged over the elements around each node,

.. math::

    \bar J_a = \frac{\sum_{e \ni a} V_e J_e}{\sum_{e \ni a} V_e}, \qquad
    \bar J_e = \frac1{d+1} \sum_{a \in e} \bar J_a ,

so there is one volume constraint per node (one per d dofs) instead of one per
element. Each element's deformation gradient is corrected to carry that volume,
F̄ = (J̄/J)^{1/d} F (in plane strain the in-plane block, F₃₃ = 1), and every law of the
element (the springs, the viscous flow) sees F̄ (the "F-bar" idea, de Souza Neto et
al. 1996, with a nodal average instead of an element patch). At small strain this is
the B̄ method with the same average: ε̄ = ε + (θ̄ - θ)/d · I, θ the volumetric strain,
so the small- and finite-strain models still agree in the limit. The price: each
element couples with the elements around its nodes, the stiffness has a two-ring
pattern (about 2-3 times the entries) and the band is about twice as wide.

Choices (``Body(volumetric=...)``, ``[body] volumetric`` in files):

- :class:`ElementVolume` (``"element"``): plain P1, today's model.
- :class:`NodalVolume` (``"nodal"``): the averaged nodal volume above.
- :class:`AutoVolumetric` (``"auto"``, the default): nodal for ν ≥ ``threshold``
  (0.45), element otherwise. It needs the value of ν: where ν is traced (a fit of ν,
  a ``vmap`` over ν) it takes the element formulation; choose explicitly there.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import numpy as np
import scipy.sparse as sp

__all__ = [
    "AbstractVolumetric",
    "ElementVolume",
    "NodalVolume",
    "AutoVolumetric",
    "volumetric_from_name",
    "averaging_matrix",
    "averaged_strain_matrices",
]


class AbstractVolumetric(eqx.Module):
    """How the elements measure their volume change (final subclasses below)."""

    name: ClassVar[str]


class ElementVolume(AbstractVolumetric):
    """Plain P1: the volume ratio of each element (locks as ν → 1/2)."""

    name: ClassVar[str] = "element"


class NodalVolume(AbstractVolumetric):
    """The averaged nodal volume (locking-free; see the module docstring)."""

    name: ClassVar[str] = "nodal"


LOCKING_POISSON = 0.45  # from here plain P1 elements lock noticeably (see AutoVolumetric)


class AutoVolumetric(AbstractVolumetric):
    """:class:`NodalVolume` where ν ≥ ``threshold``, else :class:`ElementVolume`.

    Attributes:
        threshold: Poisson's ratio from which plain P1 locks noticeably: on a coarse
            mesh its forces then exceed the converged ones by several per cent, where
            the nodal average stays within about one.
    """

    threshold: float = eqx.field(static=True, default=LOCKING_POISSON)
    name: ClassVar[str] = "auto"

    def resolve(self, poisson) -> AbstractVolumetric:
        """The formulation for Poisson's ratio ``poisson`` (element where it is traced)."""
        try:
            nu = float(np.max(np.asarray(poisson)))
        except Exception:  # noqa: BLE001 - a tracer has no value
            return ElementVolume()
        return NodalVolume() if nu >= self.threshold else ElementVolume()


def volumetric_from_name(name: str | AbstractVolumetric) -> AbstractVolumetric:
    """``"element" | "nodal" | "auto"`` (scenario files, the CLI) as a formulation type."""
    if isinstance(name, AbstractVolumetric):
        return name
    for cls in (ElementVolume, NodalVolume, AutoVolumetric):
        if name == cls.name:
            return cls()
    raise ValueError(f"volumetric must be element | nodal | auto, got {name!r}")


def averaging_matrix(elements: np.ndarray, w: np.ndarray, n_nodes: int) -> sp.csr_matrix:
    """P (m × m) with J̄_e = Σ_e' P_ee' J_e' (module docstring); rows sum to 1."""
    m, k = elements.shape
    rows = elements.ravel()
    cols = np.repeat(np.arange(m), k)
    A = sp.csr_matrix((np.repeat(w, k), (rows, cols)), shape=(n_nodes, m))  # Σ_e∋a V_e ·
    Vn = np.asarray(A.sum(axis=1)).ravel()
    A = sp.diags(1.0 / Vn) @ A  # nodal average
    N = sp.csr_matrix((np.full(m * k, 1.0 / k), (cols, rows)), shape=(m, n_nodes))
    return sp.csr_matrix(N @ A)


def averaged_strain_matrices(B: np.ndarray, edofs: np.ndarray, P: sp.csr_matrix, n_dof: int, dim: int) -> sp.csr_matrix:
    """B̄ of every element as one sparse matrix (m·nv × n_dof): row e·nv + v is
    component v (Voigt) of ε̄_e = ε_e + (θ̄_e - θ_e)/d · I."""
    m, nv, kd = B.shape
    rows = np.repeat(np.arange(m * nv).reshape(m, nv), kd, axis=1).reshape(m, nv, kd)
    cols = np.broadcast_to(edofs[:, None, :], (m, nv, kd))
    Bs = sp.csr_matrix((B.ravel(), (rows.ravel(), cols.ravel())), shape=(m * nv, n_dof))
    mvec = np.r_[np.ones(dim), np.zeros(nv - dim)]
    div = sp.csr_matrix(
        (np.einsum("v,mvi->mi", mvec, B).ravel(), (np.repeat(np.arange(m), kd), edofs.ravel())), shape=(m, n_dof)
    )
    corr = (P @ div - div) / dim  # (θ̄ - θ)/d per element, (m × n_dof)
    expand = sp.kron(sp.identity(m), sp.csr_matrix(mvec[:, None]), format="csr")  # (m·nv × m)
    return sp.csr_matrix(Bs + expand @ corr)
