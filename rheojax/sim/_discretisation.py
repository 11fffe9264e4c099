"""The mesh work of a scenario, done once in numpy: the assembly of Jλ, Jμ and the mass
matrices, the band layout of their pattern, and the element data of the finite-strain
laws -- with ``volumetric = "auto"`` for both volumetric formulations, the averaged one
built the first time a material needs it."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import numpy as np
from jaxtyping import ArrayLike, Float

from .._resources import check_mesh
from ..fe._assembly import Assembly, assemble
from ..fe._hyperelastic import Elements, elements
from ..fe._kinematics import Finite
from ..fe._linear import AutoLinear, Layout, LinearSolver, build_layout
from ..fe._volumetric import AutoVolumetric, NodalVolume
from ..mesh._mesh import Mesh
from ._body import Body
from ._static import Deferred, Ref

__all__ = ["Discretisation"]


class Discretisation(eqx.Module):
    """The mesh work of a scenario: assembly and band layout of the body's mesh.

    Attributes:
        asm: Jλ, Jμ and mass matrices on one sparse pattern (:mod:`rheojax.fe._assembly`).
        layout: the linear-solver backend's layout of that pattern: block-banded
            (:mod:`rheojax.fe._linalg`) or sparse (:mod:`rheojax.fe._sparse`).
        body: thickness, density, gravity, plane hypothesis, kinematics.
        elements: per-element data of the finite-strain laws and the strain
            diagnostics (:mod:`rheojax.fe._hyperelastic`).
        nodal: with ``body.volumetric`` "auto", the same discretisation with the
            averaged nodal volume (chosen by :meth:`resolve` from ν; built the first
            time a material asks for it), else None.
        averaged: whether asm, layout and elements are those of the averaged nodal
            volume (static).
        linear: the backend choice, and ``linear_reason`` why it gave this layout.
    """

    mesh_ref: Ref = eqx.field(static=True)
    asm: Assembly
    layout: Layout
    body: Body = eqx.field(static=True)
    elements: Elements | None = None
    nodal_ref: Ref | None = eqx.field(static=True, default=None)  # Ref(Deferred) of the variant
    averaged: bool = eqx.field(static=True, default=False)
    linear: LinearSolver = eqx.field(static=True, default=AutoLinear())
    linear_reason: str = eqx.field(static=True, default="")

    @property
    def nodal(self) -> Discretisation | None:
        return None if self.nodal_ref is None else self.nodal_ref.obj.get()

    @classmethod
    def build(cls, mesh: Mesh, body: Body = Body(), linear: LinearSolver = AutoLinear()) -> Discretisation:
        vol = body.volumetric
        averaged = isinstance(vol, NodalVolume)
        check_mesh(mesh.n_nodes, mesh.dim)
        asm = assemble(mesh, body.depth, body.density, nodal_volume=averaged)
        layout, why = build_layout(linear, asm.rows, asm.cols, asm.n_dof, mesh.dim, mesh.nodes)
        finite = isinstance(body.kinematics, Finite)
        el = elements(mesh, body.depth, asm, layout, averaged=averaged and finite)
        nodal = None
        if isinstance(vol, AutoVolumetric):  # both variants: ν picks one at simulate time
            alt = dataclasses.replace(body, volumetric=NodalVolume())
            nodal = Ref(Deferred(lambda: cls.build(mesh, alt, linear)))
        return cls(Ref(mesh), asm, layout, body, el, nodal, averaged, linear, why)

    def resolve(self, poisson: Float[ArrayLike, "*batch"]) -> Discretisation:
        """The discretisation a material with Poisson's ratio ``poisson`` runs on: this
        one, or with ``"auto"`` the averaged nodal volume where ν ≥ the threshold
        (:class:`rheojax.AutoVolumetric`; a traced ν takes this one)."""
        vol = self.body.volumetric
        # nodal_ref, not nodal: the averaged variant is built only where ν asks for it
        if self.nodal_ref is not None and isinstance(vol, AutoVolumetric):
            return self.select(isinstance(vol.resolve(poisson), NodalVolume))
        return self

    def select(self, averaged: bool) -> Discretisation:
        """This discretisation (``averaged`` as its own) or its averaged alternative."""
        if averaged == self.averaged:
            return self
        if averaged and self.nodal is not None:
            return self.nodal
        raise ValueError(f"this discretisation has no {'averaged' if averaged else 'element'} variant")

    @property
    def mesh(self) -> Mesh:
        return self.mesh_ref.obj

    @property
    def gravity(self) -> np.ndarray:
        return self.body.gravity_vector(self.asm.dim)

    def body_force(self) -> np.ndarray:
        """Weight of the lumped nodal masses, per dof (N)."""
        return self.asm.mass_lumped * np.tile(self.gravity, self.asm.n_dof // self.asm.dim)
