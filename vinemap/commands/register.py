"""``vinemap register``: target stocks onto a reference row, from two PLY point clouds."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import click

if TYPE_CHECKING:
    from processing.registration import RegistrationResult


@click.command("register")
@click.option(
    "--reference",
    "reference",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    required=True,
    help="Reference row point cloud (PLY, metres, projected CRS; per-point stock_id used if present).",
)
@click.option(
    "--target",
    "target",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    required=True,
    help="Target (new acquisition) point cloud, same CRS.",
)
@click.option(
    "--out",
    "out",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="result.json to write.",
)
@click.option(
    "--method",
    type=click.Choice(["global", "paper"]),
    default="global",
    show_default=True,
    help="global: exact order-preserving assignment over the row; paper: the paper's groups of 3.",
)
@click.option(
    "--plot",
    "plot",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="PNG of the row from above, before and after, with the matches.",
)
@click.option(
    "--eps",
    "eps_m",
    type=float,
    default=0.30,
    show_default=True,
    help="DBSCAN radius (m) when there is no stock_id.",
)
def register(reference: Path, target: Path, out: Path, method: str, plot: Path | None, eps_m: float) -> None:  # fmt: skip
    """Register the stocks of TARGET onto those of REFERENCE; write result.json (and a plot)."""
    from processing.plyio import PlyError, read_ply
    from processing.registration import Method, RegistrationError
    from processing.registration import register as run_registration
    from processing.registration.sides import cluster_stocks

    try:
        ref, tgt = read_ply(reference), read_ply(target)
        for cloud in (ref, tgt):  # cluster here, so that the plot knows which point went where
            if cloud.stock_id is None:
                cloud.stock_id = cluster_stocks(cloud.points, eps_m=eps_m)
        result = run_registration(
            ref.points, ref.stock_id, tgt.points, tgt.stock_id, method=cast(Method, method)
        )
    except (PlyError, RegistrationError) as err:
        raise click.ClickException(str(err)) from err
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    tmp.write_text(json.dumps(result.to_json(), indent=1))
    tmp.replace(out)
    if plot is not None:
        plot_result(result, ref.points, ref.stock_id, tgt.points, tgt.stock_id, plot)
    click.echo(
        f"{result.matched()}/{len(result.target)} target stocks matched onto {len(result.reference)} reference "
        f"stocks, {len(result.unmatched_reference)} reference stocks unmatched, {result.seconds:.2f} s -> {out}"
    )


def plot_result(
    result: RegistrationResult, ref_pts: Any, ref_ids: Any, tgt_pts: Any, tgt_ids: Any, path: Path
) -> Path:
    """Top view in the row's frame (x along the row, y across it, stretched), before and after.

    After: each matched target stock moved by its own transform, the others by the interpolated field.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from processing.registration import DeformationField

    step = max(1, (len(ref_pts) + len(tgt_pts)) // 60000)  # keep the PNG quick to draw
    rp, tp, tid = ref_pts[::step], tgt_pts[::step], tgt_ids[::step]
    centres = np.array(
        [r["centroid"] for r in result["reference"]]
        or [t["centroid"] for t in result["target"]]
        or [[0.0, 0.0, 0.0]]
    )
    origin = centres[0]
    xy = centres[:, :2] - centres[:, :2].mean(axis=0)
    axis = np.linalg.svd(xy, full_matrices=False)[2][0] if len(centres) > 1 else np.array([1.0, 0.0])
    axis = axis if axis[0] >= 0 else -axis
    rot = np.array([[axis[0], axis[1]], [-axis[1], axis[0]]])

    def view(p: Any) -> Any:
        return (np.asarray(p)[..., :2] - origin[:2]) @ rot.T

    moved = tp.copy()
    field = DeformationField.from_result(result) if any(t["transform"] for t in result["target"]) else None
    for t in result["target"]:
        sel = tid == t["id"]
        if t["transform"] is not None:
            m = np.array(t["transform"])
            moved[sel] = tp[sel] @ m[:3, :3].T + m[:3, 3]
        elif field is not None:
            moved[sel] = field(tp[sel])
    ref_c = {r["id"]: view(r["centroid"]) for r in result["reference"]}
    fig, axes = plt.subplots(2, 1, figsize=(16, 6), sharex=True, sharey=True)
    for ax, pts, title, after in ((axes[0], tp, "before", False), (axes[1], moved, "after", True)):
        a, b = view(rp), view(pts)
        ax.scatter(a[:, 0], a[:, 1], s=0.3, c="tab:green", label="reference", rasterized=True)
        ax.scatter(b[:, 0], b[:, 1], s=0.3, c="tab:purple", label="target", rasterized=True)
        for t in result["target"]:
            c = np.array(t["centroid"])
            if after and t["transform"] is not None:
                m = np.array(t["transform"])
                c = m[:3, :3] @ c + m[:3, 3]
            elif after and field is not None:
                c = field(c[None])[0]
            c = view(c)
            for rid in [t["match"], *t.get("merged_with", [])] if t["match"] is not None else []:
                ax.plot([c[0], ref_c[rid][0]], [c[1], ref_c[rid][1]], "-", lw=0.6, c="tab:orange")
            if t["match"] is None:
                ax.plot(c[0], c[1], "x", c="tab:red", ms=6)
        n_match = sum(t["match"] is not None for t in result["target"])
        ax.set_title(
            f"{title} ({result['method']}): {n_match} matches (orange lines), unmatched target stocks (red x)"
        )
        ax.set_ylabel("across the row (m)")
    axes[1].set_xlabel(
        f"along the row (m), from reference stock {result['reference'][0]['id'] if result['reference'] else '-'}"
    )
    axes[0].legend(loc="upper right", markerscale=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
