"""Materials: presets, validation messages, flat-dict round trips, traced use."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rheojax as rj
from rheojax import Material, MaterialError


def test_presets_are_table_one():
    clay = Material.preset("clay")
    assert float(clay.poisson) == 0.2902
    assert np.allclose(clay.E, [3.7731e4, 8.0952e4])
    assert np.allclose(clay.c, [1.1247e7, 5.9559e5])
    assert np.allclose(clay.alpha, [2.0444e6, 1.0179e5])
    sw = Material.preset("sweets")
    assert np.allclose(sw.force_set, [2.7672e7 + 2.7657e7, 6.0402e4 + 6.4650e3])
    assert np.allclose(sw.deformation_set, [2.7672e7 - 2.7657e7, 6.0402e4 - 6.4650e3])


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(E=[-1.0, 2.0]), "E1 must be > 0"),
        (dict(E=[1.0, 0.0]), "E2 must be > 0"),
        (dict(c=[0.0, 5.0]), "c1 must be > 0"),
        (dict(alpha=[0.0, 5.0]), r"c2 - \|alpha2\| must be > 0"),
        (dict(alpha=[-12.0, 1.0]), r"c1 - \|alpha1\| must be > 0"),
        (dict(poisson=0.5), "Poisson's ratio must lie in"),
        (dict(poisson=-1.0), "Poisson's ratio must lie in"),
        (dict(c3=-1.0), "c3 must be >= 0"),
        (dict(E=[1.0, float("nan")]), "E must be finite"),
        (dict(c=[1.0, 2.0, 3.0]), "same number of branches"),
    ],
)
def test_invalid_parameters_raise_clear_errors(kw, msg):
    args = dict(poisson=0.3, E=[1.0, 2.0], c=[10.0, 5.0], alpha=[1.0, 1.0], c3=0.0)
    args.update(kw)
    with pytest.raises(MaterialError, match=msg):
        Material(**args)


def test_flat_dict_round_trip_and_errors():
    m = Material.preset("sweets", c3=12.0)
    assert Material.from_dict(m.to_dict()).to_dict() == m.to_dict()
    with pytest.raises(MaterialError, match="unknown material key 'E_1'"):
        Material.from_dict({"poisson": 0.3, "E1": 1.0, "c1": 2.0, "E_1": 3.0})
    with pytest.raises(MaterialError, match="missing 'c2'"):
        Material.from_dict({"poisson": 0.3, "E1": 1.0, "c1": 2.0, "E2": 3.0})
    with pytest.raises(MaterialError, match="unknown material preset 'steel'"):
        Material.preset("steel")
    three = Material(0.3, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], c3=7.0)
    d = three.to_dict()
    assert d["c3"] == 6.0 and d["c_parallel"] == 7.0
    assert Material.from_dict(d).to_dict() == d


def test_a_material_shows_its_numbers():
    m = rj.Material.preset("clay")
    assert repr(m).startswith("Material(poisson=0.2902, E1=37731, E2=80952, c1=1.1247e+07")
    html = m._repr_html_()
    assert "<td>E1</td><td>37731</td><td>Pa</td>" in html and "<td>c_parallel</td>" in html
    batched = jax.vmap(lambda e: rj.Material(0.3, e[None], jnp.ones(1)))(jnp.ones(3))
    assert "f64[3]" in repr(batched) or "f32[3]" in repr(batched)  # batched: shapes, not numbers


def test_traced_construction_skips_checks_and_vmaps():
    def f(e1):
        m = Material(0.3, jnp.stack([e1, 2.0 * e1]), [10.0, 5.0])
        return jnp.sum(m.rates(1.0))

    assert np.allclose(jax.vmap(f)(jnp.array([1.0, 2.0])), [0.5, 1.0])
    assert np.isclose(jax.grad(f)(1.0), 0.5)


def test_rates_switch_sets():
    m = Material(0.3, [2.0], [10.0], [4.0])
    assert np.allclose(m.rates(1.0), 2.0 / 14.0)
    assert np.allclose(m.rates(-1.0), 2.0 / 6.0)
