"""``backstepping sweep SPEC.toml --out STUDY.zarr|STUDY.nc`` (issue 14, ``docs/sweep.md``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, TextIO

import numpy as np

__all__ = ["add_sweep_parser", "plot_study"]


def add_sweep_parser(sub: Any) -> None:
    p = sub.add_parser(
        "sweep",
        help="a parameter study on Dask: designs (and simulations, robustness, kernels) over a grid or Monte Carlo",
        description="Run the study of SPEC.toml (docs/sweep.md) on a local dask.distributed cluster (or --scheduler) "
        "and write one xarray Dataset: a dimension per varied name (or `sample`), the scalar figures as "
        "variables, a status per point.",
    )
    p.add_argument("spec", metavar="SPEC.toml", help="the study specification")
    p.add_argument("--out", required=True, metavar="STUDY.zarr|STUDY.nc", help="the study to write (.zarr or .nc)")
    p.add_argument("--workers", type=int, metavar="N", help="workers of the local cluster (default: the number of cores; "
                   "0: compute in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="use the existing dask.distributed cluster at ADDRESS")
    p.add_argument("--resume", action="store_true", help="continue an interrupted study: skip the points already in "
                   "the store STUDY.partial")
    p.add_argument("--plot", metavar="FIG.png", help="also draw each scalar figure against the first one or two parameters")
    p.set_defaults(handler=_sweep)


def _sweep(args: argparse.Namespace, out: TextIO) -> int:
    from .cli import EXIT_OK, UsageError, _Progress
    from .sweep import SweepSpecError, read_spec, run_sweep

    target = Path(args.out)
    if target.suffix not in (".zarr", ".nc"):
        raise UsageError("--out", f"{target}: must end in .zarr or .nc")
    if args.workers is not None and args.workers < 0:
        raise UsageError("--workers", f"must be at least 0, is {args.workers}")
    if args.workers is not None and args.scheduler is not None:
        raise UsageError("--workers", "is for the local cluster: not with --scheduler")
    if args.plot is not None and Path(args.plot).suffix.lower() not in (".png", ".pdf", ".svg"):
        raise UsageError("--plot", f"{args.plot}: must end in .png, .pdf or .svg")
    try:
        spec = read_spec(args.spec)
    except SweepSpecError as exc:
        raise UsageError(None, str(exc)) from None
    if spec.plant is not None and Path(spec.plant).resolve() == target.resolve():
        raise UsageError("--out", "would overwrite the plant file")
    total = int(np.prod(spec.shape))
    step = max(1, total // 20)
    with _Progress("sweep", fractions=True) as progress:
        progress.stage(f"{total} points")

        def report(done: int, of: int) -> None:
            progress(done / of if of else 1.0)
            if progress.style == "lines" and (done % step == 0 or done == of):
                progress.stage(f"{done}/{of} points")

        try:
            result = run_sweep(spec, out=target, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                               progress=report)
        except SweepSpecError as exc:
            raise UsageError(None, str(exc)) from None
        if args.plot is not None:
            progress.stage("plot")
            plot_study(result.dataset, Path(args.plot))
    ds = result.dataset
    status = np.asarray(ds["status"].values, dtype=object).ravel()
    ok = int(sum(s == "ok" for s in status))
    refused = int(sum(str(s).startswith("refused") for s in status))
    failed = int(sum(str(s).startswith("failed") for s in status))
    verified = ""
    for loop in ("c", "o"):
        name = f"verification_{loop}_passed"
        if name in ds:
            v = np.asarray(ds[name].values, dtype=float).ravel()
            verified += f"; {'state feedback' if loop == 'c' else 'observer'} verified at {int(np.nansum(v))} of {total}"
    where = (f"{result.workers} worker{'s' if result.workers != 1 else ''}" if result.workers else "this process")
    out.write(f"swept {total} points ({result.computed} computed now on {where}, {result.skipped} already in the store) "
              f"in {result.seconds:.1f} s: {ok} ok, {refused} refused, {failed} failed{verified}; wrote {target}"
              + (f" and {args.plot}" if args.plot else "") + "\n")
    return EXIT_OK


def plot_study(ds: Any, path: Path) -> None:
    """Each scalar figure against the first parameter (one line per value of the second), or for a
    sample dimension against the first drawn parameter (coloured by the second)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import atomic_write
    from .sweep import SCALARS

    point_dims = list(ds["status"].dims)
    names = [k for k in SCALARS if k in ds and k != "seconds" and ds[k].dims == tuple(point_dims)]
    cols = min(3, max(1, len(names)))
    rows = max(1, -(-len(names) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    drawn = [k for k in ds.data_vars if ds[k].dims == ("sample",) and k not in SCALARS and k not in ("status", "run")]
    for ax, name in zip(axes.ravel(), names, strict=False):
        da = ds[name]
        if point_dims[-1] == "sample" and len(point_dims) == 1:
            if drawn:
                sc = ax.scatter(ds[drawn[0]].values, da.values, s=8,
                                c=ds[drawn[1]].values if len(drawn) > 1 else None, cmap="viridis")
                ax.set_xlabel(drawn[0])
                if len(drawn) > 1:
                    fig.colorbar(sc, ax=ax, label=drawn[1])
            else:
                ax.plot(ds["sample"].values, da.values, ".", ms=3)
                ax.set_xlabel("sample")
        else:
            x = point_dims[0]
            flat = da.transpose(x, ...).values.reshape(da.sizes[x], -1)
            if len(point_dims) >= 2:
                second = point_dims[1]
                labels = [f"{second} = {v:g}" for v in ds[second].values] if second in ds.coords else None
                rest = int(np.prod([da.sizes[d] for d in point_dims[2:]])) if len(point_dims) > 2 else 1
                for j in range(flat.shape[1]):
                    lab = labels[j // rest] if labels is not None and j % rest == 0 else None
                    ax.plot(ds[x].values, flat[:, j], "o-", ms=3, label=lab)
                if labels is not None:
                    ax.legend(fontsize=7)
            else:
                ax.plot(ds[x].values, flat[:, 0], "o-", ms=3)
            ax.set_xlabel(x)
        ax.set_title(name, fontsize=9)
        ax.grid(True, alpha=0.3)
    for ax in axes.ravel()[len(names):]:
        ax.set_visible(False)
    fig.tight_layout()

    def write(tmp: Path) -> None:
        fig.savefig(tmp, format=path.suffix.lstrip(".").lower() or "png", dpi=110)

    try:
        atomic_write(path, write)
    finally:
        plt.close(fig)
