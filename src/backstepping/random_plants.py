"""Random plants of the class (plant), for property tests, benchmarks and studies.

``random_plant(rng, form=...)`` draws a plant file (TOML text) with smooth, spatially varying
coefficients in the orderings of Section II (theta_1 > ... > theta_{n_-} > 0; lambda^-_1 > ... >
lambda^-_{n_-} > 0 > lambda^+_1 > ... > lambda^+_{n_+}, each with a +-12 % variation in z that keeps
the order), a reaction F and an A (zero diagonal) with every entry non-zero, random Robin
coefficients Q_0 and boundary couplings Q_+, Q_-, and small couplings in a random subset of the
blocks of (HGmat) that the form admits:

* ``form="feedback"`` (Definition 1): a full invertible H_3^1 of any sign pattern; any of G_1^1 ...
  G_1^5 (local, w'(1), local in z, Volterra, Fredholm), G_2^1 ... G_2^3, G_3^1 ... G_3^3;
* ``form="feedforward"`` (Definition 2): a full invertible G_3^2 of any sign pattern; any of
  H_1^1 ... H_1^5, H_2^1 ... H_2^3, H_3^1 ... H_3^3.

The same seed gives the same plant.  ``mu`` is drawn so that the target decay rate
mu_max - mu lies in [-3, -1].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .plant import Plant

__all__ = ["RandomPlant", "random_plant", "FEEDBACK_BLOCKS", "FEEDFORWARD_BLOCKS"]

Form = Literal["feedback", "feedforward"]

#: the coupling blocks each form admits besides its full invertible one (H_3^1, G_3^2)
FEEDBACK_BLOCKS = ("G1_1", "G1_2", "G1_3", "G1_4", "G1_5", "G2_1", "G2_2", "G2_3", "G3_1", "G3_2", "G3_3")
FEEDFORWARD_BLOCKS = ("H1_1", "H1_2", "H1_3", "H1_4", "H1_5", "H2_1", "H2_2", "H2_3", "H3_1", "H3_2", "H3_3")


@dataclass(frozen=True)
class RandomPlant:
    """A drawn plant: its file text, the loaded plant, the design parameter mu (mu_c or mu_o)
    and the blocks it couples through."""

    text: str
    plant: Plant
    mu: float
    blocks: tuple[str, ...]
    seed: int

    @property
    def label(self) -> str:
        return f"seed {self.seed}: n_- = {self.plant.n_minus}, n_+ = {self.plant.n_plus}, blocks {' '.join(self.blocks)}"


def _num(x: float) -> str:
    return f"{x:.6g}"


def _matrix(rows: list[list[str]]) -> str:
    return "[" + ", ".join("[" + ", ".join(r) + "]" for r in rows) + "]"


def _q(s: str) -> str:
    return f'"{s}"'


class _Draw:
    """Numbers on a 1/1000 lattice of [lo, hi] (no denormals or 17-digit numbers in the file)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def u(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * int(self.rng.integers(0, 1001)) / 1000.0

    def coin(self, p: float = 0.5) -> bool:
        return bool(self.rng.random() < p)

    def sign(self) -> float:
        return 1.0 if self.coin() else -1.0

    def decreasing(self, k: int, lo: float, hi: float) -> list[float]:
        """k values from below hi down, consecutive ratios in [1.6, 2] (the +-12 % variations keep
        them ordered on [0, 1])."""
        top = self.u(min(lo * 1.6 ** max(k - 1, 0), hi), hi)
        out = []
        for _ in range(k):
            out.append(top)
            top /= self.u(1.6, 2.0)
        return out

    def invertible(self, m: int) -> list[list[str]]:
        """A full m x m matrix of any sign pattern, condition number below 8."""
        while True:
            M = np.array([[self.sign() * self.u(0.6, 1.8) if i == j else self.u(-0.8, 0.8) for j in range(m)]
                          for i in range(m)])
            if np.linalg.cond(M) < 8.0:
                return [[_num(v) for v in row] for row in M]


def _coefficients(d: _Draw, m: int, p: int) -> list[str]:
    n = m + p
    theta = [_q(f"{_num(b)}*(1 + {_num(d.u(-0.12, 0.12))}*sin({_num(d.u(1, 4))}*z + {_num(d.u(0, 6.3))}))")
             for b in d.decreasing(m, 0.5, 2.5)]
    lam = [_q(f"{_num(b)}*(1 + {_num(d.u(-0.12, 0.12))}*cos({_num(d.u(1, 3))}*z))") for b in d.decreasing(m, 1.5, 8.0)]
    lam += [_q(f"-{_num(b)}*(1 + {_num(d.u(-0.12, 0.12))}*z)") for b in d.decreasing(p, 1.5, 6.0)[::-1]]
    F = [[_q(f"{_num(d.u(-0.5, 2.5) if i == j else d.u(-0.6, 0.6))} + {_num(d.u(-0.5, 0.5))}*cos(pi*z)")
          for j in range(m)] for i in range(m)]
    A = [[_q("0") if i == j else _q(f"{_num(d.u(-0.6, 0.6))} + {_num(d.u(-0.4, 0.4))}*z") for j in range(n)]
         for i in range(n)]
    Q0 = [_num(d.u(-0.5, 1.0)) for _ in range(m)]
    lines = ["[parabolic]", f"theta = [{', '.join(theta)}]", f"F = {_matrix(F)}", f"Q0 = [{', '.join(Q0)}]",
             "[hyperbolic]", f"lambda = [{', '.join(lam)}]", f"A = {_matrix(A)}"]
    if p:
        lines.append(f"Qplus = {_matrix([[_num(d.u(-1, 1)) for _ in range(m)] for _ in range(p)])}")
        lines.append(f"Qminus = {_matrix([[_num(d.u(-1, 1)) for _ in range(p)] for _ in range(m)])}")
    return lines


def _block_entries(d: _Draw, m: int, p: int, s: float = 0.6) -> dict[str, tuple[int, int, object]]:
    """(rows, cols, entry drawer) of every coupling block of (HGmat)."""
    n = m + p
    fz = lambda: _q(f"{_num(d.u(-s, s))} + {_num(d.u(-s, s))}*z")  # noqa: E731
    loc = lambda: _q(f"{_num(d.u(-s, s))}*sin(pi*z)")  # noqa: E731
    vol = lambda: _q(f"{_num(d.u(-s, s))}*exp({_num(d.u(-1, 1))}*(z - zeta))")  # noqa: E731
    fre = lambda: _q(f"{_num(d.u(-s, s))}*cos(z + {_num(d.u(-1, 1))}*zeta)")  # noqa: E731
    const = lambda: _num(d.u(-s, s))  # noqa: E731
    small = lambda: _num(d.u(-0.25, 0.25))  # noqa: E731 - w'(1) couplings: keep the loop gain small
    intg = lambda: _q(f"{_num(d.u(-s, s))}*(1 + zeta)")  # noqa: E731
    sq = lambda: _q(f"{_num(d.u(-s, s))}*zeta^2")  # noqa: E731
    return {
        "G1_1": (n, m, fz), "G1_2": (n, m, lambda: _q(f"{small()}*(1 - z/2)")), "G1_3": (n, m, loc),
        "G1_4": (n, m, vol), "G1_5": (n, m, fre), "G2_1": (p, m, const), "G2_2": (p, m, small),
        "G2_3": (p, m, intg), "G3_1": (m, m, const), "G3_2": (m, m, const), "G3_3": (m, m, sq),
        "H1_1": (m, m, fz), "H1_2": (m, p, lambda: _q(f"{_num(d.u(-s, s))}*(1 - z)")), "H1_3": (m, n, loc),
        "H1_4": (m, n, vol), "H1_5": (m, n, fre), "H2_1": (m, m, const), "H2_2": (m, p, const),
        "H2_3": (m, n, intg), "H3_1": (m, m, lambda: _num(d.u(-1.5, 1.5))), "H3_2": (m, p, const),
        "H3_3": (m, n, sq),
    }


def random_plant(
    seed: int, *, form: Form, n_minus: int | None = None, n_plus: int | None = None,
    max_n_minus: int = 4, max_n_plus: int = 3, blocks: tuple[str, ...] | None = None, p_block: float = 0.5,
) -> RandomPlant:
    """Draw a plant in strict feedback (``form="feedback"``) or strict feedforward form.

    ``n_minus`` in 1..max_n_minus and ``n_plus`` in 0..max_n_plus are drawn where not given; each
    admissible block is present with probability ``p_block`` unless ``blocks`` names them (every
    entry of a present block is drawn non-zero)."""
    from .design.target import mu_max
    from .plantfile import loads_plant

    if form not in ("feedback", "feedforward"):
        raise ValueError(f"form must be 'feedback' or 'feedforward', got {form!r}")
    d = _Draw(np.random.default_rng(seed))
    m = int(n_minus) if n_minus is not None else int(d.rng.integers(1, max_n_minus + 1))
    p = int(n_plus) if n_plus is not None else int(d.rng.integers(0, max_n_plus + 1))
    lines = [f'name = "random plant {form} {seed}"'] + _coefficients(d, m, p)
    full, admissible = ("H3_1", FEEDBACK_BLOCKS) if form == "feedback" else ("G3_2", FEEDFORWARD_BLOCKS)
    lines += ["[coupling]", f"{full} = {_matrix(d.invertible(m))}"]
    entries = _block_entries(d, m, p)
    chosen = [b for b in admissible if (b in blocks if blocks is not None else d.coin(p_block))]
    present = []
    for name in chosen:
        rows, cols, entry = entries[name]
        if rows == 0 or cols == 0:
            continue
        lines.append(f"{name} = {_matrix([[entry() for _ in range(cols)] for _ in range(rows)])}")  # type: ignore[operator]
        present.append(name)
    text = "\n".join(lines) + "\n"
    plant = loads_plant(text, path=f"<random {form} {seed}>")
    mu = mu_max(plant) + d.u(1.0, 3.0)
    return RandomPlant(text=text, plant=plant, mu=float(mu), blocks=(full,) + tuple(present), seed=int(seed))
