"""Figures of simulation runs.

matplotlib is imported inside the functions only (never when the package is imported), and
figures are drawn on the non-interactive Agg canvas, so plotting works without a display and
leaves pyplot's global state alone.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np


if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .results import SimulationData

__all__ = [
    "figure_simulation",
    "render_simulation",
    "plot_simulation",
    "plot_norms_against_rates",
    "NormCurve",
    "plot_norm_panels",
    "supported_formats",
]


def supported_formats() -> frozenset[str]:
    """File suffixes (without dot) that :func:`plot_simulation` can write."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    return frozenset(FigureCanvasAgg.get_supported_filetypes())


def _image(ax: Axes, z: np.ndarray, t: np.ndarray, values: np.ndarray, title: str, fig: Figure) -> None:
    # values: (nt, nz); z horizontal, t vertical
    finite = values[np.isfinite(values)]
    vmax = float(np.max(np.abs(finite))) if finite.size else 1.0
    vmax = vmax if vmax > 0 else 1.0
    uniform = all(a.size > 1 and np.allclose(np.diff(a), (a[-1] - a[0]) / (a.size - 1), rtol=1e-9, atol=0.0)
                  for a in (z, t))
    if uniform:  # an image of cells centred on the nodes (as shading="nearest"), drawn ~10x faster
        hz, ht = (z[-1] - z[0]) / (z.size - 1), (t[-1] - t[0]) / (t.size - 1)
        mesh = ax.imshow(values, origin="lower", aspect="auto", interpolation="nearest", cmap="RdBu_r",
                         vmin=-vmax, vmax=vmax,
                         extent=(z[0] - hz / 2, z[-1] + hz / 2, t[0] - ht / 2, t[-1] + ht / 2))
    else:
        mesh = ax.pcolormesh(z, t, values, shading="nearest", cmap="RdBu_r", vmin=-vmax, vmax=vmax, rasterized=True)
    ax.set_title(title)
    ax.set_xlabel("z")
    ax.set_ylabel("t")
    fig.colorbar(mesh, ax=ax)


def figure_simulation(result: SimulationData, *, title: str | None = None) -> Figure:
    """A figure of a run: one image panel over (z, t) per component of w and of x (and of the
    estimation errors where the run has an observer), and the norm over time on a log scale."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = np.asarray(result.t, dtype=float)
    z_w = np.asarray(result.z_w, dtype=float)
    z_x = np.asarray(result.z_x, dtype=float)
    w = np.asarray(result.w, dtype=float)
    x = np.asarray(result.x, dtype=float)
    m, n = w.shape[1], x.shape[1]
    w_hat = getattr(result, "w_hat", None)
    x_hat = getattr(result, "x_hat", None)
    panels: list[tuple[np.ndarray, np.ndarray, str]] = []
    panels += [(z_w, w[:, i, :], f"$w_{{{i + 1}}}(z,t)$") for i in range(m)]
    panels += [(z_x, x[:, j, :], f"$x_{{{j + 1}}}(z,t)$") for j in range(n)]
    if w_hat is not None:
        e = w - np.asarray(w_hat, dtype=float)
        panels += [(z_w, e[:, i, :], rf"$w_{{{i + 1}}} - \hat w_{{{i + 1}}}$") for i in range(m)]
    if x_hat is not None:
        e = x - np.asarray(x_hat, dtype=float)
        panels += [(z_x, e[:, j, :], rf"$x_{{{j + 1}}} - \hat x_{{{j + 1}}}$") for j in range(n)]

    # one group of rows per kind of panel: w, x, then the estimation errors
    groups: list[list[tuple[np.ndarray, np.ndarray, str]]] = [panels[:m], panels[m : m + n]]
    rest = panels[m + n :]
    if w_hat is not None:
        groups.append(rest[:m])
        rest = rest[m:]
    if rest:
        groups.append(rest)
    ncols = min(4, max(m, n))
    rows_of = [-(-len(g) // ncols) for g in groups]
    nrows = sum(rows_of) + 1
    height = 3.0 * nrows + 0.6
    fig = Figure(figsize=(4.0 * ncols, height))  # a fixed grid: constrained layout costs seconds
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(
        nrows, ncols, left=0.06, right=0.98, bottom=0.55 / height, top=1 - 0.85 / height, hspace=0.55, wspace=0.35
    )
    row0 = 0
    for group, nr in zip(groups, rows_of, strict=True):
        for k, (z, values, label) in enumerate(group):
            ax = fig.add_subplot(grid[row0 + k // ncols, k % ncols])
            _image(ax, z, t, values, label, fig)
        row0 += nr

    ax = fig.add_subplot(grid[nrows - 1, :])
    curves = [(np.asarray(result.norm, dtype=float), r"$(\|w\|_w^2 + \|x\|_n^2)^{1/2}$")]
    error_norm = getattr(result, "error_norm", None)
    if error_norm is not None:
        curves.append((np.asarray(error_norm, dtype=float), "estimation error"))
    positive = False
    for values, label in curves:
        ok = np.isfinite(values) & (values > 0)
        positive |= bool(np.any(ok))
        ax.plot(t[ok], values[ok], label=label)
    if positive:
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "the norm is zero throughout", transform=ax.transAxes, ha="center")
    ax.set_xlabel("t")
    ax.set_ylabel("norm")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best")
    mode = getattr(result, "mode", "")
    fig.suptitle(title if title is not None else f"simulation ({mode})", y=1 - 0.12 / height, va="top")
    return fig


def render_simulation(result: SimulationData, *, fmt: str, title: str | None = None) -> bytes:
    """The bytes of the figure of :func:`figure_simulation` in the format ``fmt`` (``"png"``...)."""
    fmt = fmt.lower()
    if fmt not in supported_formats():
        raise ValueError(
            f"cannot write figures of type {fmt!r} (supported: {', '.join(sorted(supported_formats()))})"
        )
    fig = figure_simulation(result, title=title)
    buffer = io.BytesIO()
    fig.savefig(buffer, format=fmt, dpi=120)
    return buffer.getvalue()


def plot_simulation(result: SimulationData, path: str | Path, *, title: str | None = None) -> None:
    """Draw :func:`figure_simulation` and write it to ``path`` atomically (format from the
    suffix, for example ``.png``, ``.pdf`` or ``.svg``)."""
    path = Path(path)
    data = render_simulation(result, fmt=path.suffix.lstrip("."), title=title)
    from .results import write_atomically

    def write(tmp: Path) -> None:
        tmp.write_bytes(data)

    write_atomically(path, write)


def plot_norms_against_rates(
    curves: list[tuple[np.ndarray, np.ndarray, str, float | None]],
    path: str | Path,
    *,
    title: str,
) -> None:
    """The norms ``(t, norm, label, predicted rate)`` on a log scale, each with the line
    ||x(0)|| exp(rate t) of its predicted rate; written atomically (PNG by the suffix)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .io import atomic_write

    fig = Figure(figsize=(6.4, 4.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for t, norm, label, rate in curves:
        line = ax.semilogy(t, norm, label=label)[0]
        if rate is not None:
            ax.semilogy(t, norm[0] * np.exp(rate * t), "--", color=line.get_color(), label=f"predicted rate {rate:.3f}")
    ax.set_xlabel("t")
    ax.set_ylabel("L2 norm")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.12, top=0.92)  # fixed: tight_layout costs ~0.5 s
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=120)
    data = buf.getvalue()
    atomic_write(Path(path), lambda p: p.write_bytes(data))


@dataclass(frozen=True, kw_only=True)
class NormCurve:
    """One norm over time for :func:`plot_norm_panels`, with its predicted decay rate.

    The dashed reference line is ``norm(anchor) exp(rate (t - anchor))`` (through the curve at
    t = ``anchor``, for example the start of the window a rate is fitted on); ``fitted`` (a rate
    fitted on ``window``) is shown in the legend and the window is shaded; ``style`` is the
    curve's matplotlib line style."""

    t: np.ndarray
    norm: np.ndarray
    label: str
    rate: float | None = None
    rate_label: str = "predicted rate"
    anchor: float = 0.0
    fitted: float | None = None
    window: tuple[float, float] | None = None
    style: str = "-"


def plot_norm_panels(
    panels: Sequence[tuple[str, Sequence[NormCurve]]],
    path: str | Path,
    *,
    title: str | None = None,
) -> None:
    """Side-by-side panels of norms on a log scale against their predicted rates (the counterpart
    of the paper's Fig. 5: observer error, left; compensator closed loop, right); written
    atomically, the format from the suffix of ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .io import atomic_write

    fig = Figure(figsize=(5.6 * len(panels), 4.2))
    FigureCanvasAgg(fig)
    for k, (panel_title, curves) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        for c in curves:
            t = np.asarray(c.t, dtype=float)
            norm = np.asarray(c.norm, dtype=float)
            ok = np.isfinite(norm) & (norm > 0)
            label = c.label if c.fitted is None else f"{c.label} (fitted rate {c.fitted:.3f})"
            line = ax.semilogy(t[ok], norm[ok], c.style, label=label)[0]
            if c.rate is not None:
                y0 = float(np.interp(c.anchor, t, norm))
                ax.semilogy(t, y0 * np.exp(c.rate * (t - c.anchor)), "--", color=line.get_color(),
                            label=f"{c.rate_label} {c.rate:.3f}")
            if c.window is not None:
                ax.axvspan(*c.window, color=line.get_color(), alpha=0.08, lw=0)
        ax.set_xlabel("t")
        ax.set_ylabel("L2 norm")
        ax.set_title(panel_title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    # fixed margins (tight_layout costs ~0.5 s per figure)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.12, top=0.86 if title else 0.92, wspace=0.22)
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=120)
    data = buf.getvalue()
    atomic_write(Path(path), lambda p: p.write_bytes(data))
