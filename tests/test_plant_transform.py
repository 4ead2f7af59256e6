"""Issue 12: the plant with advection Phi, any diag(A) and states in any order (plant_transform)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from backstepping.analysis import fit_rate
from backstepping.expressions import parse_expression
from backstepping.plant import BLOCKS, MatrixFunction, Plant, PlantError
from backstepping.plant_transform import (
    Permutation,
    Scaling,
    design_observer_any,
    design_state_feedback_any,
    permute_plant,
    scale_plant,
    transform_plant,
)
from backstepping.random_plants import random_plant
from backstepping.simulate.loop import SimulationOptions, simulate_state_feedback
from backstepping.simulate.observer import simulate_observer

Z = frozenset({"z"})


def _e(text: str) -> object:
    return parse_expression(text, variables=Z)


def _with_advection(plant: Plant, *, phi: list[str], a_diag: list[str]) -> Plant:
    """The plant with Phi and a diagonal of A added (entries as expressions)."""
    A = [list(row) for row in plant.A.entries]
    for j, a in enumerate(a_diag):
        A[j][j] = _e(a)
    return replace(plant, Phi=tuple(_e(f) for f in phi),
                   A=MatrixFunction(entries=tuple(tuple(r) for r in A), args=("z",)), source=None)


def _reversal(plant: Plant) -> Permutation:
    """Every index set listed backwards (the plant's x_- and x_+ each reversed)."""
    m, p = plant.n_minus, plant.n_plus
    return Permutation(w=np.arange(m)[::-1].copy(), x=np.concatenate([np.arange(m)[::-1], m + np.arange(p)[::-1]]),
                       minus=np.arange(m)[::-1].copy(), plus=np.arange(p)[::-1].copy())


def _user_plant(seed: int, *, form: str, m: int, p: int, phi: list[str]) -> tuple[Plant, float]:
    rp = random_plant(seed, form=form, n_minus=m, n_plus=p)  # type: ignore[arg-type]
    a_diag = [f"{0.4 * (-1) ** j}*cos({j + 1}*z)" for j in range(m + p)]
    user = permute_plant(_with_advection(rp.plant, phi=phi, a_diag=a_diag), _reversal(rp.plant))
    return user, rp.mu


def _samples(plant: Plant) -> dict[str, np.ndarray]:
    """Every quantity of the plant sampled on [0, 1] (or [0, 1]^2)."""
    z = np.linspace(0.0, 1.0, 41)
    out = {"theta": plant.Theta(z), "lambda": plant.Lambda(z), "Phi": plant.Phi_diagonal(z), "F": plant.F(z),
           "A": plant.A(z), "Q0": plant.Q0, "Qplus": plant.Qplus, "Qminus": plant.Qminus,
           "w0": plant.initial_w(z), "x0": plant.initial_x(z)}
    zz, ss = np.meshgrid(z[::4], z[::4], indexing="ij")
    for name, spec in BLOCKS.items():
        b = plant.block(name)
        out[name] = b() if not spec.args else (b(z) if len(spec.args) == 1 else b(zz, ss))
    return out


@pytest.mark.parametrize(("seed", "form", "m", "p"), [(11, "feedback", 2, 2), (12, "feedforward", 3, 1), (13, "feedback", 1, 0)])
def test_transform_and_back_is_the_identity_on_every_block(seed: int, form: str, m: int, p: int) -> None:
    rp = random_plant(seed, form=form, n_minus=m, n_plus=p)  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    phi = [f"{rng.uniform(-1, 1):.3f}*(1 + z) + {rng.uniform(-0.5, 0.5):.3f}*sin(2*z)" for _ in range(m)]
    a_diag = [f"{rng.uniform(-1, 1):.3f}*exp(-z)" for _ in range(m + p)]
    x0 = tuple(_e(f"sin({k + 1}*z)") for k in range(m + p))
    w0 = tuple(_e(f"cos({k + 1}*z)") for k in range(m))
    base = replace(_with_advection(rp.plant, phi=phi, a_diag=a_diag), x0=x0, w0=w0)
    user = permute_plant(base, _reversal(base))
    tr = transform_plant(user)
    assert not tr.paper.paper_form_failures()
    back, _ = scale_plant(tr.paper, tr.scaling.inverse())
    back = permute_plant(back, tr.permutation.inverse())
    want, got = _samples(user), _samples(back)
    for key, value in want.items():
        np.testing.assert_allclose(got[key], value, rtol=1e-9, atol=1e-9, err_msg=key)


def test_permutation_is_exact_and_invertible() -> None:
    rp = random_plant(14, form="feedback", n_minus=3, n_plus=2)
    perm = _reversal(rp.plant)
    there = permute_plant(rp.plant, perm)
    assert there.paper_form_failures()  # listed backwards
    back = permute_plant(there, perm.inverse())
    for key, value in _samples(rp.plant).items():
        np.testing.assert_array_equal(_samples(back)[key], value, err_msg=key)


def _decay_window(plant: Plant, t_end: float) -> tuple[float, float]:
    return (min(plant.D + 1.0, 0.5 * t_end), t_end)


def test_state_feedback_on_the_users_plant() -> None:
    """Phi != 0 (Phi(1) = 0), a_ii != 0, every index set listed backwards: the closed-loop spectrum
    with the returned gains, on the simulator's discretisation of the user's plant, is the target;
    the simulated norm decays at alpha_c."""
    user, mu = _user_plant(3, form="feedback", m=2, p=1, phi=["0.8*(1-z)", "-0.6*z*(1-z)"])
    design = design_state_feedback_any(user, mu_c=mu, n=100)
    ver = design.verification
    assert ver.passed, ver.summary()
    assert ver.relative_error < ver.tolerance
    ordered = design.transform.ordered
    ordered = replace(ordered, x0=tuple(_e("sin(3*z)") for _ in range(ordered.n)),
                      w0=tuple(_e("cos(2*z)") for _ in range(ordered.n_minus)))
    t_end = 5.0
    sim = simulate_state_feedback(ordered, k_w=design.k_w_ordered, k_x=design.k_x_ordered, t_end=t_end,
                                  options=SimulationOptions(n_w=64, n_x=256, n_out=201))
    rate = fit_rate(sim.t, sim.norm, window=_decay_window(ordered, t_end))
    assert abs(rate - design.alpha_c) < 0.01 * abs(design.alpha_c), (rate, design.alpha_c)


def test_actuated_boundary_term_of_phi_at_one_is_cancelled_by_the_state_feedback() -> None:
    """Phi(1) != 0 with G_3^2 and H_3^1: the w~(1) term at z = 1 is cancelled; G_1^2/G_2^2 absent."""
    rp = random_plant(5, form="feedback", n_minus=2, n_plus=1, blocks=("G1_4", "G3_2"))
    user = permute_plant(_with_advection(rp.plant, phi=["0.5 + 0.3*z", "-0.4"], a_diag=["0.3", "0", "-0.2*z"]),
                         _reversal(rp.plant))
    design = design_state_feedback_any(user, mu_c=rp.mu, n=100)
    assert design.transform.dropped == ("G3_2",)
    assert design.verification.passed, design.verification.summary()
    with pytest.raises(PlantError, match="observer") as info:
        design.transform.require_designable(loop="observer")
    assert info.value.key == "parabolic.Phi"


def test_w1_term_in_the_domain_is_refused() -> None:
    rp = random_plant(3, form="feedback", n_minus=2, n_plus=1)
    assert rp.plant.has("G1_2") and rp.plant.has("H3_1")
    user = _with_advection(rp.plant, phi=["0.5", "0.2"], a_diag=["0", "0", "0"])
    with pytest.raises(PlantError, match="G1_2") as info:
        design_state_feedback_any(user, mu_c=rp.mu, n=40)
    assert info.value.key == "parabolic.Phi"


def test_observer_on_the_users_plant() -> None:
    """Observer error of a plant with Phi (Phi(1) = 0), a_ii != 0, reversed states: spectrum and decay."""
    user, mu = _user_plant(12, form="feedforward", m=2, p=1, phi=["0.6*(1-z)^2", "-0.5*(1-z)"])
    obs = design_observer_any(user, mu_o=mu, n=100)
    ver = obs.verification
    assert ver.passed, ver.summary()
    ordered = obs.transform.ordered
    t_end = 5.0
    sim = simulate_observer(ordered, gains=obs.gains_ordered, t_end=t_end,
                            options=SimulationOptions(n_w=64, n_x=256, n_out=201),
                            w_hat0=lambda z: np.stack([np.cos(2 * z)] * ordered.n_minus),
                            x_hat0=lambda z: np.stack([np.sin(3 * z)] * ordered.n))
    assert sim.error_norm is not None
    rate = fit_rate(sim.t, sim.error_norm, window=_decay_window(ordered, t_end))
    assert abs(rate - obs.alpha_o) < 0.01 * abs(obs.alpha_o), (rate, obs.alpha_o)


def test_paper_form_and_its_scaled_permuted_version_give_the_same_trajectories() -> None:
    rp = random_plant(7, form="feedback", n_minus=2, n_plus=2)
    x0 = tuple(_e(f"sin({k + 2}*z)") for k in range(rp.plant.n))
    w0 = tuple(_e(f"cos({k + 1}*z)") for k in range(rp.plant.n_minus))
    paper = replace(rp.plant, x0=x0, w0=w0, source=None)
    phi = [_e("0.7*(1-z)"), _e("-0.5*(1-z)*z")]
    adiag = [_e("0.3*cos(z)"), _e("-0.4"), _e("0.2*z"), _e("0.5")]

    def sigma(z: np.ndarray) -> np.ndarray:
        return np.stack([np.broadcast_to(-f(z=z), z.shape) for f in phi], axis=-1) / (2.0 * paper.Theta(z))

    def mu(z: np.ndarray) -> np.ndarray:
        return np.stack([np.broadcast_to(-f(z=z), z.shape) for f in adiag], axis=-1) / paper.Lambda(z)

    scaling = Scaling(sigma=sigma, mu=mu)
    ordered_user, _ = scale_plant(paper, scaling.inverse())  # Phi and diag(A) as above
    np.testing.assert_allclose(ordered_user.Phi_diagonal(np.linspace(0, 1, 5)),
                               np.stack([f(z=np.linspace(0, 1, 5)) for f in phi], axis=-1), atol=1e-12)
    user = permute_plant(ordered_user, _reversal(paper))
    direct = design_state_feedback_any(paper, mu_c=rp.mu, n=60, verify=False)
    mapped = design_state_feedback_any(user, mu_c=rp.mu, n=60, verify=False)
    opts = SimulationOptions(n_w=48, n_x=128, n_out=41)
    a = simulate_state_feedback(paper, k_w=direct.k_w, k_x=direct.k_x, t_end=2.0, options=opts)
    ordered = mapped.transform.ordered
    b = simulate_state_feedback(ordered, k_w=mapped.k_w_ordered, k_x=mapped.k_x_ordered, t_end=2.0, options=opts)
    # b is the user's plant (ordered): its w = s w~, x = d x~ with w~, x~ those of the paper plant
    sw = mapped.transform.scaling.s(a.z_w)  # (Nw+1, m)
    dx = mapped.transform.scaling.d(a.z_x)
    w_back = b.w / sw.T[None]
    x_back = b.x / dx.T[None]
    scale = np.max(np.abs(a.x[0])) + np.max(np.abs(a.w[0]))
    err = max(np.max(np.abs(w_back - a.w)), np.max(np.abs(x_back - a.x))) / scale
    print(f'relative trajectory difference {err:.3e}')
    assert err < 1e-3, err  # measured 1.2e-4
