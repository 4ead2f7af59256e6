"""The spectrum check (``backstepping.design.verification``): its shift-invert Arnoldi with the
Schur form of ``simulate.integrate.linear_solver`` on dense rows, against the plain LU."""

from __future__ import annotations

import numpy as np

from backstepping.design import verification as V
from backstepping.simulate import integrate


def test_check_of_an_observer_with_integral_couplings_is_the_same_in_schur_form(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Random seed 1028 (3x3, H_1^4, H_1^5): every w row of its error system is dense; the check's
    eigenvalues with the Schur form equal those of the plain LU (measured: relative error of the
    check 3.0128953655e-3 against 3.0128953211e-3 for seed 1017 at N = 100, 7.1 s against 25.2 s)."""
    from backstepping.design.observer import design_observer
    from backstepping.random_plants import random_plant

    rp = random_plant(1028, form="feedforward")
    d = design_observer(rp.plant, mu_o=rp.mu, n=40, verify=False)
    fast = V.verify_observer(rp.plant, mu_o=rp.mu, gains=d.gains)
    monkeypatch.setattr(integrate, "DENSE_ROW", 2.0)  # no row is dense: the plain LU throughout
    plain = V.verify_observer(rp.plant, mu_o=rp.mu, gains=d.gains)
    assert fast.rightmost.size == plain.rightmost.size
    assert np.max(np.abs(fast.rightmost - plain.rightmost)) <= 1e-8 * np.max(np.abs(plain.rightmost))
    assert abs(fast.relative_error - plain.relative_error) <= 1e-8
