r"""The paper's analytic model: plate force (Eq. 5-6) and residual deformation (Eq. 7),
plus the switched residual identity.

While a plate drives the body quasi-statically with a fixed constraint set, every
field is self-similar: the velocity is d'(t) p̂, where p̂ is the static response to a
unit plate displacement (p̂ = 1 on the plate's moving dofs, p̂_f = -K_ff^{-1} K_fc p̂_c,
K = M_γ), and branch i's force is F_i = E_i a_i(t) M_γ p̂ with

.. math:: a_i' = d'(t) - r_i(t) a_i,  \qquad r_i = E_i / (c_i + κ α_i).

For a push at constant speed this gives Eq. 5-6 exactly; for any piecewise-linear plate
trajectory and a switch time the a_i are piecewise exponentials, evaluated in closed
form here. The plate force (compression positive) is

.. math:: F(t) = -\,s\, G\, \big(Σ_i E_i a_i(t) + c_3 d'(t)\big),

with G = Σ_plate (M_γ p̂)·e_axis the *geometry factor* (one static FE solve; it depends
on the mesh, the constraints and Poisson's ratio only, and is differentiable in it)
and s = ±1 the push direction.

Residual deformation. Summing η_i/E_i times branch i's equation and integrating,
with κ switching at t_s (before the release t_r) from η⁺ = c + α to η⁻ = c - α:

.. math::

    (Σ_i η_i^- + c_3)\, M_γ u(∞) = \int_0^{∞} F\,dt
        + Σ_i \frac{η_i^+ - η_i^-}{E_i} F_i(t_s) - Σ_i (η_i^+ - η_i^-)\, M_γ u(t_s)

on the dofs that are free after release. Without a switch (η⁺ = η⁻) this is Eq. 7:
M_γ u(∞) = ∫F dt / (Σ η_i + c3). In the self-similar phase both sides are multiples of
M_γ p̂, so u(∞) = ρ w with w = K'^{-1}(M_γ p̂) (K' the stiffness with the plate
released) and the scalar ρ of :func:`residual_scale`.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..fe._lifting import lift_pattern
from ..sim._errors import ScenarioError
from ..sim._material import Material, lame_factors
from ..sim._protocol import Trajectory
from ..sim._scenario import Scenario

__all__ = [
    "GeometryFactor",
    "geometry_factor",
    "branch_amplitudes",
    "rate_response",
    "plate_force",
    "residual_scale",
    "push_hold_force",
    "recovery_scale",
]


class GeometryFactor(eqx.Module):
    """Static response of a scenario to a unit plate displacement.

    Attributes:
        G: plate force per unit modulus per unit plate displacement (N/(Pa·m)).
        p: displacement pattern p̂ for a unit plate displacement (ndof,).
        Mp: nodal force pattern M_γ p̂ (ndof,).
        w: residual pattern K'^{-1} (M_γ p̂)_{f'} with the plate released (ndof,), or
            zeros if the plate is never released.
        sign: push direction s (±1) along the plate axis.
    """

    G: Float[Array, ""]
    p: Float[Array, " ndof"]
    Mp: Float[Array, " ndof"]
    w: Float[Array, " ndof"]
    sign: float = eqx.field(static=True)


def _plate(scenario: Scenario):
    if scenario.force_on is None or scenario.force_on not in [c.name for c in scenario.constraints]:
        raise ScenarioError("the analytic model needs a scenario with a moving plate (a prescribed constraint)")
    j = [c.name for c in scenario.constraints].index(scenario.force_on)
    con = scenario.constraints[j]
    return j, con


def geometry_factor(scenario: Scenario, poisson: Float[ArrayLike, ""], *, residual: bool = True) -> GeometryFactor:
    """One static FE solve for the plate pattern p̂ (and one more for the residual
    pattern w with the plate released, unless ``residual=False``)."""
    j, con = _plate(scenario)
    disc = scenario.discretisation.resolve(poisson)
    asm, lay = disc.asm, disc.layout
    d = asm.dim
    axis = con.components[0]
    gl, gm = lame_factors(poisson, scenario.body.plane)
    K = asm.stiffness(gl, gm)
    segments = scenario.schedule.segments
    seg = next((s for s in segments if j in s.cset.active), None)
    if seg is None:
        raise ScenarioError(f"plate {con.name!r} is never active")
    cs = seg.cset
    plate_dofs = np.asarray(con.nodes) * d + axis
    pc = np.zeros(asm.n_dof)
    pc[plate_dofs] = 1.0
    pc = jnp.asarray(pc)
    free = jnp.asarray(cs.free)
    p = lift_pattern(asm, lay, K, free, pc)
    Mp = asm.matvec(K, p)
    G = jnp.sum(Mp[jnp.asarray(plate_dofs)])
    after = [s for s in segments if j not in s.cset.active and s.t0 >= seg.t1]
    if residual and after:
        free2 = jnp.asarray(after[0].cset.free)
        w = lay.solve_values(K, Mp, free2)
    else:
        w = jnp.zeros(asm.n_dof)
    sign = float(con.push[axis]) if con.push is not None else -1.0
    return GeometryFactor(G=G, p=p, Mp=Mp, w=w, sign=sign)


def _pieces(trajectory, t_end: float, t_switch: float | None):
    """Static piece boundaries on [0, t_end] where d' and κ are constant."""
    b = {0.0, float(t_end)}
    for t in trajectory.times:
        if 0 < t < t_end:
            b.add(float(t))
    if t_switch is not None and 0 < t_switch < t_end:
        b.add(float(t_switch))
    b = np.array(sorted(b))
    mid = 0.5 * (b[:-1] + b[1:])
    slope = trajectory.velocity_np(mid).reshape(len(mid), -1)[:, 0]
    kappa = np.where((t_switch is not None) & (mid >= (t_switch if t_switch is not None else np.inf)), -1.0, 1.0)
    return b, slope, kappa


def _ex(r, L):
    """(1 - exp(-r L)) / r, stable for small r."""
    return -jnp.expm1(-r * L) / r


def _piecewise_amplitudes(rates, b, slope, ts):
    """Solve a' = d'(t) - r a, a(0) = 0, exactly on pieces [b_k, b_k+1) where d' =
    slope[k] and r = rates[k] (shape (P, R): a rate per piece and per column).
    Returns a at ``ts`` (T, R) and ∫_0^{b[-1]} a dt (R,)."""
    a0 = jnp.zeros(rates.shape[1:])
    starts, integ = [], jnp.zeros(rates.shape[1:])
    for k in range(len(b) - 1):
        r, L = rates[k], b[k + 1] - b[k]
        starts.append(a0)
        ex = _ex(r, L)
        integ = integ + a0 * ex + slope[k] / r * (L - ex)
        a0 = a0 * jnp.exp(-r * L) + slope[k] * ex
    starts = jnp.stack(starts)
    ts = jnp.asarray(ts)
    k = jnp.clip(jnp.searchsorted(jnp.asarray(b), ts, side="right") - 1, 0, len(b) - 2)
    tau = (ts - jnp.asarray(b)[k])[:, None]
    rk = rates[k]
    a = starts[k] * jnp.exp(-rk * tau) + jnp.asarray(slope)[k][:, None] * _ex(rk, tau)
    return a, integ


def branch_amplitudes(
    material: Material,
    trajectory: Trajectory,
    ts: Float[ArrayLike, " T"] | Sequence[float],
    t_end: float,
    t_switch: float | None = None,
) -> tuple[Float[Array, "T N"], Float[Array, " N"]]:
    """a_i(t) (metres) for the plate trajectory d(t), at times ``ts`` in [0, t_end];
    also returns the integrals A_i = ∫_0^{t_end} a_i dt. Shapes (T, N) and (N,)."""
    b, slope, kappa = _pieces(trajectory, t_end, t_switch)
    rates = jnp.stack([material.E / material.viscosity(k) for k in kappa])
    return _piecewise_amplitudes(rates, b, slope, ts)


def rate_response(
    rates: Float[ArrayLike, " N"], trajectory: Trajectory, ts: Float[ArrayLike, " T"] | Sequence[float], t_end: float
) -> tuple[Float[Array, "T N"], Float[Array, " N"]]:
    """a(t) for constant relaxation rates ``rates`` (R,): the response of a branch of
    rate r to the plate motion, so that the plate force of branches (E_i, η_i) is
    s G Σ_i η_i r_i a(r_i, t) -- linear in the η_i once the rates are fixed."""
    b, slope, _ = _pieces(trajectory, t_end, None)
    rates = jnp.broadcast_to(jnp.asarray(rates), (len(b) - 1,) + jnp.shape(rates))
    return _piecewise_amplitudes(rates, b, slope, ts)


def plate_force(
    material: Material,
    geometry: GeometryFactor,
    trajectory: Trajectory,
    ts: Float[ArrayLike, " T"] | Sequence[float],
    t_release: float,
    t_switch: float | None = None,
) -> Float[Array, " T"]:
    """Analytic plate force (N, compression positive) at ``ts`` < t_release:
    F = s G (Σ_i E_i a_i + c3 d')."""
    a, _ = branch_amplitudes(material, trajectory, ts, t_release, t_switch)
    ts = jnp.asarray(ts)
    dv = trajectory.velocity(ts).reshape(ts.shape[0], -1)[:, 0]
    return geometry.sign * geometry.G * (a @ material.E + material.c3 * dv)


def residual_scale(
    material: Material, trajectory: Trajectory, t_release: float, t_switch: float | None = None
) -> Float[Array, ""]:
    """ρ with u(∞) = ρ w (see module docstring); t_switch None means no switch."""
    if t_switch is not None and t_switch > t_release:
        raise ValueError("the closed-form residual needs the switch at or before the release")
    ts = jnp.asarray([t_switch if t_switch is not None else 0.0])
    a, A = branch_amplitudes(material, trajectory, ts, t_release, t_switch)
    d_rel = float(np.ravel(trajectory.position_np(t_release))[0])
    integral = A @ material.E + material.c3 * d_rel
    if t_switch is None:
        return integral / (jnp.sum(material.force_set) + material.c3)
    d_s = float(np.ravel(trajectory.position_np(t_switch))[0])
    dn = material.force_set - material.deformation_set
    extra = jnp.sum(dn * a[0]) - jnp.sum(dn) * d_s
    return (integral + extra) / (jnp.sum(material.deformation_set) + material.c3)


def push_hold_force(
    material: Material,
    G: Float[ArrayLike, ""],
    speed: float,
    push_time: float,
    ts: Float[ArrayLike, " T"] | Sequence[float],
) -> Float[Array, " T"]:
    """Eq. 5-6 literally: force (N) for a push at ``speed`` then hold, given the
    geometry factor G (any number of branches, c3 included)."""
    ts = jnp.asarray(ts)
    eta = material.force_set
    r = material.E / eta
    push = jnp.sum(eta * -jnp.expm1(-r * ts[:, None]), axis=1) + material.c3
    hold = jnp.sum(eta * -jnp.expm1(-r * push_time) * jnp.exp(-r * (ts[:, None] - push_time)), axis=1)
    return jnp.asarray(speed * G * jnp.where(ts <= push_time, push, hold))


def recovery_scale(
    material: Material,
    trajectory: Trajectory,
    t_release: float,
    ts: Float[ArrayLike, " T"] | Sequence[float],
    t_switch: float | None = None,
) -> Float[Array, " T"]:
    """β(t) with u(t) = β(t) p̂ for every t (quasi-static, no gravity, plate released
    at ``t_release`` onto a body whose remaining supports have p̂ = 0, e.g. a flat
    sample on its floor).

    Before the release β = d(t). In the massless limit the whole state stays
    proportional to p̂ afterwards: branch amplitudes b_i obey b' = A b with
    A = 1 wᵀ - diag(r), w_j = E_j r_j / ΣE (c3 = 0, after the elastic jump
    b_i -> b_i - Σ_j E_j b_j / ΣE) or A = -(1/c3) 1 Eᵀ - diag(r) (c3 > 0, no jump), and
    β' = wᵀ b or -Eᵀ b / c3. Solved with one matrix exponential per time.
    """
    ts = jnp.asarray(ts)
    t_s = t_switch if t_switch is not None else None
    a, _ = branch_amplitudes(material, trajectory, jnp.array([t_release]), t_release, t_s)
    b0 = a[0]
    d_r = float(np.ravel(trajectory.position_np(t_release))[0])
    E, c3 = material.E, material.c3
    Et = jnp.sum(E)
    kappa_after = -1.0 if (t_switch is not None and t_switch <= t_release) else 1.0
    r = E / material.viscosity(kappa_after)
    pos = c3 > 0
    c3s = jnp.where(pos, c3, 1.0)
    jump = jnp.where(pos, 0.0, jnp.sum(E * b0) / Et)
    b_plus = b0 - jump
    beta_plus = d_r - jump
    wv = jnp.where(pos, -E / c3s, E * r / Et)  # β' = wv · b
    A = jnp.outer(jnp.ones_like(E), wv) - jnp.diag(r)
    N = E.shape[0]
    M = jnp.zeros((N + 1, N + 1)).at[:N, :N].set(A).at[N, :N].set(wv)

    def after(tau):
        z = jax.scipy.linalg.expm(M * tau) @ jnp.concatenate([b_plus, jnp.zeros(1)])
        return beta_plus + z[N]

    d_t = trajectory.position(ts).reshape(ts.shape[0], -1)[:, 0]
    tau = jnp.maximum(ts - t_release, 0.0)
    beta_after = jax.vmap(after)(tau)
    return jnp.where(ts < t_release, d_t, beta_after)
