"""The compiled point interpolation of the hyperbolic kernel equals the numpy reference.

``kernels._interpolation.point_weights`` (numba) must give the weights of
``hyperbolic._point_weights_numpy`` to rounding, at random points of the triangle, on the
diagonal, at z = 1 and on both sides of the jump lines, for the examples and for random plants
with kink lines (n_- up to 4, n_+ up to 3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backstepping import Plant
from backstepping.kernels import hyperbolic as H
from backstepping.kernels.hyperbolic import solve_hyperbolic_kernel_for
from backstepping.random_plants import random_plant

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _points(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    z = rng.random(count)
    s = z * rng.random(count)
    grid = np.linspace(0.0, 1.0, 41)
    z = np.concatenate([z, grid, np.ones(41), grid, np.full(41, 1e-3)])
    s = np.concatenate([s, grid, grid, np.zeros(41), np.linspace(0.0, 1e-3, 41)])
    return z, s


def _compare(K: H.HyperbolicKernel, rng: np.random.Generator) -> int:
    z, s = _points(rng, 3000)
    checked = 0
    for ents in K._entries:
        for ent in ents:
            absx = np.abs(K._transit[ent.i](z))
            pieces = [np.zeros(len(z), dtype=np.intp)]
            if ent.two_piece:  # every point as seen from both sides (one-sided limits on the line)
                pieces.append(np.ones(len(z), dtype=np.intp))
            for piece in pieces:
                c1, w1, k1 = H._point_weights(ent, K._transit, absx, s, piece)
                c2, w2, k2 = H._point_weights_numpy(ent, K._transit, absx, s, piece)
                np.testing.assert_allclose(w1, w2, rtol=0, atol=1e-13)
                np.testing.assert_allclose(k1, k2, rtol=0, atol=1e-13)
                used = w2 != 0.0
                assert np.array_equal(c1[used], c2[used])
                checked += 1
    return checked


@pytest.mark.parametrize("name", ["paper-example-1.toml", "paper-example-2.toml"])
def test_examples(name: str) -> None:
    K = solve_hyperbolic_kernel_for(Plant.from_toml(EXAMPLES / name), n=40, rows="all")
    assert _compare(K, np.random.default_rng(7)) >= 4


@pytest.mark.parametrize("seed", [3, 11, 29])
def test_random_plants_with_kinks(seed: int) -> None:
    rp = random_plant(seed, form="feedback", n_minus=3, n_plus=2)
    K = solve_hyperbolic_kernel_for(rp.plant, n=30, rows="all")
    assert any(ent.breaks for ents in K._entries for ent in ents)  # the kink branches are reached
    assert _compare(K, np.random.default_rng(seed)) >= 25


@pytest.mark.parametrize("name", ["paper-example-1.toml", "paper-example-2.toml"])
def test_transit_tables_equal_numpy(name: str) -> None:
    """``_Hermite.__call__`` and ``inv`` (compiled) equal ``call_numpy`` and ``inv_numpy`` to the
    bit, over and beyond the range, on the transit maps and their differences (the increasing and
    the decreasing ones)."""
    K = solve_hyperbolic_kernel_for(Plant.from_toml(EXAMPLES / name), n=20, rows="all")
    rng = np.random.default_rng(5)
    s = np.concatenate([rng.random(2000), np.linspace(-0.1, 1.1, 241), [0.0, 1.0, 0.5]])
    tables = list(K._transit) + [H._difference(a, b) for a in K._transit for b in K._transit if a is not b]
    for tab in tables:
        assert np.array_equal(tab(s), tab.call_numpy(s))
        assert np.array_equal(tab(s.reshape(3, -1)), tab.call_numpy(s.reshape(3, -1)))
        lo, hi = sorted((tab.v[0], tab.v[-1]))
        y = np.concatenate([lo + (hi - lo) * rng.random(2000), np.linspace(lo - 0.1, hi + 0.1, 241), tab.v[::97]])
        assert np.array_equal(tab.inv(y), tab.inv_numpy(y))
        assert tab.inv(float(y[0])).shape == ()


def test_chebfun_equals_numpy_chebyshev() -> None:
    """``_base.Chebfun`` (compiled Clenshaw) evaluates to the bit as numpy's ``Chebyshev``, for
    every coefficient count (1, 2 and more), on other domains, for its derivatives and integrals,
    and at scalars (a float) and arrays of any shape."""
    from numpy.polynomial import Chebyshev

    from backstepping.kernels._base import Chebfun, chebfun

    rng = np.random.default_rng(3)
    x = np.concatenate([rng.random(500), np.linspace(-0.2, 1.2, 70)])
    for count in (1, 2, 3, 17, 200):
        c = rng.standard_normal(count)
        for domain in ([0.0, 1.0], [-0.3, 2.5]):
            f, g = Chebfun(c, domain=domain), Chebyshev(c, domain=domain)
            assert np.array_equal(f(x), g(x))
            assert np.array_equal(f(x.reshape(-1, 19)), g(x.reshape(-1, 19)))
            assert f(0.37) == g(0.37) and np.ndim(f(0.37)) == 0
            assert np.array_equal(f.deriv()(x), g.deriv()(x)) and isinstance(f.deriv(), Chebfun)
            assert np.array_equal(f.integ()(x), g.integ()(x))
    theta = chebfun(lambda z: 1.0 + 0.5 * np.sin(3 * z))
    assert isinstance(theta, Chebfun)
    assert np.array_equal(theta(x), Chebyshev(theta.coef, domain=theta.domain)(x))


def test_lagrange_weights_equal_numpy() -> None:
    """``hyperbolic._lagrange`` (compiled) equals ``_lagrange_numpy`` to the bit, with masked
    abscissae (short stencils) among the rows."""
    rng = np.random.default_rng(9)
    absc = np.sort(rng.random((400, 4)), axis=1) + np.arange(4)[None, :]
    u = absc[:, 0] + 3 * rng.random(400)
    valid = rng.random((400, 4)) < 0.8
    valid[:, 0] = True
    assert np.array_equal(H._lagrange(absc, u, valid), H._lagrange_numpy(absc, u, valid))
