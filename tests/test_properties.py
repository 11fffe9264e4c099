"""Property tests (hypothesis) over random meshes and materials, and a fuzz test of the
scenario reader.

- the stiffness of any mesh annihilates exactly the rigid-body motions;
- the reactions balance the applied loads at every save time (quasi-static, gravity);
- while the plate holds still the force relaxes, never rises (dissipation >= 0);
- the residual identity M_γ u(∞) = ∫F dt / Σ η_i (Eq. 7) holds for any material;
- a mutated scenario file gives a scenario or a one-line error, never a traceback.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rheojax as rj
from rheojax._resources import ResourceError
from rheojax.estimate import _analytic as an
from rheojax.fe._assembly import assemble
from rheojax.io import DataError, parse_scenario
from rheojax.mesh import MeshError
from rheojax.sim import MaterialError, lame_factors

EX = Path(__file__).parents[1] / "examples"
SIM = settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


def rigid_modes(nodes: np.ndarray) -> np.ndarray:
    x = nodes - nodes.mean(0)
    d = x.shape[1]
    modes = [np.eye(d)[k][None, :].repeat(len(x), 0) for k in range(d)]
    for a, b in [(0, 1)] if d == 2 else [(0, 1), (1, 2), (0, 2)]:
        r = np.zeros_like(x)
        r[:, a], r[:, b] = -x[:, b], x[:, a]
        modes.append(r)
    return np.stack([m.ravel() for m in modes], axis=1)


@st.composite
def jittered_mesh(draw):
    """A rectangle or box of random size and resolution with its interior nodes moved
    by up to a quarter cell in random directions."""
    dim = draw(st.sampled_from([2, 2, 3]))
    n = [draw(st.integers(1, 5)) for _ in range(dim)]
    size = [draw(st.floats(0.005, 0.1)) for _ in range(dim)]
    mesh = rj.mesh.rectangle(size[0], size[1], n[0], n[1]) if dim == 2 else rj.mesh.box(*size, *n)
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    h = np.array(size) / np.array(n)
    inner = np.setdiff1d(np.arange(mesh.n_nodes), mesh.boundary_nodes())
    nodes = mesh.nodes.copy()
    nodes[inner] += rng.uniform(-0.25, 0.25, (len(inner), dim)) * h
    return rj.Mesh(nodes, mesh.elements)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(jittered_mesh(), st.floats(-0.9, 0.49))
def test_stiffness_null_space_is_exactly_the_rigid_motions(mesh, nu):
    asm = assemble(mesh, thickness=0.03)
    K = asm.dense(asm.stiffness(*lame_factors(nu)))
    R = rigid_modes(mesh.nodes)
    scale = np.abs(K).max()
    assert np.abs(K @ R).max() < 1e-10 * scale * np.abs(R).max()
    ev = np.linalg.eigvalsh(K)
    assert np.sum(ev < 1e-9 * ev.max()) == R.shape[1]


@st.composite
def materials(draw, max_tau: float = 10.0):
    """Two-branch materials with relaxation times η_i/E_i in [0.1, max_tau] s in both
    sets, E_i in [1e3, 1e6] Pa, ν in [0, 0.45)."""
    nu = draw(st.floats(0.0, 0.449))
    E = np.array([draw(st.floats(1e3, 1e6)) for _ in range(2)])
    tau_f = np.array([draw(st.floats(0.1, max_tau)) for _ in range(2)])
    tau_d = np.array([draw(st.floats(0.1, max_tau)) for _ in range(2)])
    eta_f, eta_d = E * tau_f, E * tau_d
    return rj.Material(nu, E, 0.5 * (eta_f + eta_d), 0.5 * (eta_f - eta_d))


MESH = rj.mesh.rectangle(0.03, 0.015, 6, 3)
PUSH = rj.push_hold_release(1e-3, 2.0, 3.0, 8.0)
GRAVITY = rj.flat_compression(
    MESH, PUSH, body=rj.Body(thickness=0.03, density=1200.0, gravity=9.81), switch=rj.Switch("time"), ts=41
)


@SIM
@given(materials())
def test_reactions_balance_the_weight_at_every_save_time(mat):
    res = rj.simulate(mat, GRAVITY)
    total = np.asarray(res.reactions).sum(axis=1)  # (T, d): every constraint's reaction on the body
    weight = float(np.sum(GRAVITY.discretisation.asm.mass_lumped)) / 2 * 9.81  # two dofs per node
    assert np.allclose(total[:, 0], 0.0, atol=1e-9 * weight)
    assert np.allclose(total[:, 1], weight, rtol=1e-9)


HOLD = rj.flat_compression(MESH, PUSH, body=rj.Body(thickness=0.03), ts=np.linspace(2.0, 5.0, 31))


@SIM
@given(materials())
def test_the_force_relaxes_while_the_plate_holds(mat):
    res = rj.simulate(mat, HOLD)
    ts, f = np.asarray(res.ts), np.asarray(res.force)
    hold = (ts >= 2.0) & (ts < 5.0)
    df = np.diff(f[hold])
    assert f[hold].min() > 0
    # non-increasing to within the solve's own tolerance (rtol of the state)
    assert np.all(df <= HOLD.options.rtol * f[hold].max()), df.max() / f[hold].max()


T_LONG = 400.0  # 40 times the longest relaxation time drawn
RESIDUAL = rj.flat_compression(
    MESH,
    rj.push_hold_release(1e-3, 2.0, 3.0, T_LONG),
    body=rj.Body(thickness=0.03),
    switch=rj.Switch("none"),
    ts=[0.0, 2.0, 5.0, T_LONG],
)


@pytest.mark.slow  # fast tier: test_simulate's test_residual_identity_eq_7 (Table I materials)
@SIM
@given(materials())
def test_residual_identity_for_any_material(mat):
    res = rj.simulate(mat, RESIDUAL)
    asm = RESIDUAL.discretisation.asm
    K = asm.dense(asm.stiffness(*mat.lame()))
    free = RESIDUAL.schedule.segments[-1].cset.free.astype(bool)
    traj = RESIDUAL.constraint("plate").trajectory
    geo = an.geometry_factor(RESIDUAL, mat.poisson)
    _, A = an.branch_amplitudes(mat, traj, [0.0], 5.0)
    integral = float(A @ mat.E) * np.asarray(geo.Mp)  # ∫F dt = (Σ E_i A_i) M_γ p̂
    lhs = (K @ np.asarray(res.u[-1]).ravel())[free]
    rhs = integral[free] / float(jnp.sum(mat.force_set) + mat.c3)
    assert np.max(np.abs(lhs - rhs)) <= 1e-4 * np.max(np.abs(rhs))


# -- fuzz test of the reader ------------------------------------------------------
FILES = ["clay_flat", "clay_flat_dynamic", "semicircle_square", "disk_two_instruments", "box_clay_3d"]
DOCS = {name: tomllib.loads((EX / f"{name}.toml").read_text()) for name in FILES}
VALUES = [-1, 0, 1, 3, 2.5, -0.5, 1e308, float("nan"), float("inf"), "x", "", True, [], [1, 2], {}, {"a": 1}, "stick"]
EXPECTED = (rj.ScenarioError, MeshError, DataError, MaterialError, ResourceError)


def _keys(doc, prefix=()):
    for k, v in doc.items():
        yield (*prefix, k)
        if isinstance(v, dict):
            yield from _keys(v, (*prefix, k))
        elif isinstance(v, list):
            for i, item in enumerate(v):
                if isinstance(item, dict):
                    yield from _keys(item, (*prefix, k, i))


def _get(doc, path):
    for p in path[:-1]:
        doc = doc[p]
    return doc


@st.composite
def mutated(draw):
    import copy

    name = draw(st.sampled_from(FILES))
    doc = copy.deepcopy(DOCS[name])
    for _ in range(draw(st.integers(1, 3))):
        keys = list(_keys(doc))
        if not keys:
            break
        path = draw(st.sampled_from(keys))
        parent = _get(doc, path)
        what = draw(st.sampled_from(["delete", "set", "add", "set"]))
        if what == "delete":
            del parent[path[-1]]
        elif what == "set":
            parent[path[-1]] = draw(st.sampled_from(VALUES))
        elif isinstance(parent, dict):
            parent[draw(st.sampled_from(["nz", "extra", "E3", "time", "psi", "mode"]))] = draw(st.sampled_from(VALUES))
    return name, doc


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(mutated())
def test_a_mutated_scenario_file_gives_a_scenario_or_a_one_line_error(case):
    name, doc = case
    try:
        sf = parse_scenario(doc, EX, where=f"{name}.toml: ")
    except EXPECTED as e:
        msg = str(e)
        assert msg and "\n" not in msg and "Traceback" not in msg, msg
        return
    assert sf.scenario.end_time > 0 and sf.scenario.mesh.n_nodes > 0


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.sampled_from(FILES), st.integers(0, 10**6), st.sampled_from(["truncate", "insert", "delete"]))
def test_damaged_scenario_text_gives_a_scenario_or_a_one_line_error(name, where, how):
    text = (EX / f"{name}.toml").read_text()
    k = where % (len(text) + 1)
    text = {"truncate": text[:k], "insert": text[:k] + '=["\n' + text[k:], "delete": text[:k] + text[k + 7 :]}[how]
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return  # read_toml turns this into a ScenarioError naming the file (tested in test_cli)
    try:
        parse_scenario(doc, EX, where=f"{name}.toml: ")
    except EXPECTED as e:
        assert str(e) and "\n" not in str(e), str(e)
