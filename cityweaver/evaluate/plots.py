"""Figures of an evaluation: what a user would rather look at than a table.

* ``map-<method>-<area>.png``: every ground-truth footprint of the area coloured by the
  generated building's BMQI (low = red, as in the paper's Figure 7); where BMQI is not
  available the colour is the RMSE instead (high = red), and the title says so. Buildings
  without a measured pair are grey.
* ``rmse-histogram.png``: the per-building RMSE distribution of every method.
* ``renders-<method>.png``: ground truth beside generated for the best, median and worst
  building by RMSE.

matplotlib is a dependency, imported only here and only when a figure is drawn (so other
commands do not pay for its import), through its object API with the Agg canvas (no
pyplot state, no display needed). Figure sizes are fixed (``SIZES``, pixels) so that reports
lay out the same every time.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cityweaver.errors import InputError
from cityweaver.evaluate.matching import generated_mesh
from cityweaver.io.atomic import atomic_output

DPI = 100
SIZES = {"map": (900, 900), "histogram": (900, 500), "renders": (900, 1200)}  # pixels
FACE_COLOURS = ("#6b5b4b", "#c8c8c8", "#b5453a", "#7a9cc6")  # ground, wall, roof, other


def _matplotlib() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        from matplotlib.figure import Figure
    except ImportError:
        raise InputError("--plots: matplotlib is missing from this environment "
                         "(it is a cityweaver dependency: reinstall cityweaver)") from None
    return Figure


def _figure(kind: str) -> Any:
    w, h = SIZES[kind]
    return _matplotlib()(figsize=(w / DPI, h / DPI), dpi=DPI)


def _save(fig: Any, path: Path) -> str:
    """Save atomically at the fixed size (no tight bounding box: sizes stay as declared)."""
    with atomic_output(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=DPI)
    return str(path)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "x"


# --------------------------------------------------------------------------- footprint map


def _polygon_path(geom: Any) -> Any:
    """A matplotlib Path of a shapely (Multi)Polygon, holes included."""
    from matplotlib.path import Path as MPath

    polys = list(getattr(geom, "geoms", [geom]))
    verts, codes = [], []
    for p in polys:
        if p.geom_type != "Polygon" or p.is_empty:
            continue
        for ring in [p.exterior, *p.interiors]:
            xy = np.asarray(ring.coords)[:, :2]
            verts.append(xy)
            codes.append([MPath.MOVETO] + [MPath.LINETO] * (len(xy) - 2) + [MPath.CLOSEPOLY])
    if not verts:
        return None
    return MPath(np.concatenate(verts), np.concatenate(codes))


def _colour_metric(ev: Any) -> tuple[str, str, str]:
    """(row key, colormap, label): BMQI when measured, else RMSE."""
    if any("bmqi_generated" in r for r in ev.pairs()):
        return "bmqi_generated", "RdYlGn", "BMQI of the generated building (low = red)"
    return "rmse", "RdYlGn_r", "RMSE (m) — BMQI not available (high = red)"


def footprint_map(ev: Any, area: str, path: Path) -> str:
    """Ground-truth footprints of one area coloured by the generated building's BMQI."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.patches import PathPatch

    key, cmap_name, label = _colour_metric(ev)
    values = {r["id"]: r.get(key) for r in ev.pairs() if r["area"] == area}
    finite = [v for v in values.values() if v is not None and np.isfinite(v)]
    vmax = 1.0 if key.startswith("bmqi") else max(finite, default=1.0) or 1.0
    norm = Normalize(0.0, vmax)
    fig = _figure("map")
    ax = fig.add_axes((0.08, 0.08, 0.72, 0.84))
    cmap = ScalarMappable(norm=norm, cmap=cmap_name)
    bounds = []
    for bid, ref in ev.refs.items():
        if ref.area != area or ref.footprint() is None:
            continue
        mpath = _polygon_path(ref.footprint())
        if mpath is None:
            continue
        v = values.get(bid)
        colour = cmap.to_rgba(v) if v is not None and np.isfinite(v) else (0.6, 0.6, 0.6, 1)
        ax.add_patch(PathPatch(mpath, facecolor=colour, edgecolor="black", linewidth=0.3))
        bounds.append(ref.footprint().bounds)
    if bounds:
        b = np.asarray(bounds)
        pad = 0.02 * max(np.ptp(b[:, [0, 2]]), np.ptp(b[:, [1, 3]]), 1.0)
        ax.set_xlim(b[:, 0].min() - pad, b[:, 2].max() + pad)
        ax.set_ylim(b[:, 1].min() - pad, b[:, 3].max() + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(f"{ev.method} — {area}: {len(finite)} of {len(bounds)} buildings measured")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(labelsize=7)
    cax = fig.add_axes((0.85, 0.15, 0.03, 0.7))
    fig.colorbar(cmap, cax=cax, label=label)
    return _save(fig, path)


# --------------------------------------------------------------------------- histogram


def rmse_histogram(results: dict[str, Any], path: Path) -> str:
    """Per-building RMSE of every method, as step histograms on shared bins."""
    fig = _figure("histogram")
    ax = fig.add_axes((0.1, 0.14, 0.85, 0.76))
    data = {m: np.asarray([r["rmse"] for r in ev.pairs()]) for m, ev in results.items()}
    allv = np.concatenate([v for v in data.values() if len(v)] or [np.zeros(1)])
    hi = float(np.quantile(allv, 0.99)) if len(allv) else 1.0
    bins = np.linspace(0.0, max(hi, 1e-3), 41)
    for method, v in data.items():
        if len(v):
            ax.hist(np.clip(v, 0, bins[-1]), bins=bins, histtype="step", linewidth=1.5,
                    label=f"{method} (n={len(v)}, median {np.median(v):.2f} m)")
    ax.set_xlabel("RMSE per building (m); the last bin holds everything above it")
    ax.set_ylabel("buildings")
    ax.set_title("RMSE against the ground truth")
    if any(len(v) for v in data.values()):
        ax.legend(fontsize=8)
    return _save(fig, path)


# --------------------------------------------------------------------------- renders


def _draw_mesh(ax: Any, mesh: Any, lims: np.ndarray, title: str) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    tris = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    colours = [FACE_COLOURS[int(t) % 4] for t in np.asarray(mesh.face_type)]
    ax.add_collection3d(Poly3DCollection(tris, facecolors=colours, edgecolors="#333333",
                                         linewidths=0.2))
    ax.set_xlim(*lims[:, 0])
    ax.set_ylim(*lims[:, 1])
    ax.set_zlim(*lims[:, 2])
    ax.set_box_aspect(tuple(np.maximum(np.ptp(lims, axis=0), 1e-3)))
    ax.view_init(elev=30, azim=-60)
    ax.set_axis_off()
    ax.set_title(title, fontsize=8)


def _pick_best_median_worst(pairs: Sequence[dict[str, Any]]) -> list[tuple[str, dict]]:
    ordered = sorted(pairs, key=lambda r: r["rmse"])
    if not ordered:
        return []
    picks = [("best", ordered[0]), ("median", ordered[len(ordered) // 2]),
             ("worst", ordered[-1])]
    return picks


def renders(ev: Any, path: Path) -> str:
    """Ground truth (left) beside generated (right) for the best, median and worst buildings."""
    fig = _figure("renders")
    picks = _pick_best_median_worst(ev.pairs())
    for i, (label, row) in enumerate(picks):
        gt = ev.refs[row["id"]].mesh()
        gen = generated_mesh(ev.features[row["id"]]) if row["id"] in ev.features else None
        both = np.concatenate([gt.vertices] + ([gen.vertices] if gen is not None else []))
        centre = (both.min(axis=0) + both.max(axis=0)) / 2
        half = max(float(np.ptp(both[:, :2], axis=0).max()) / 2, 1.0)
        lims = np.array([centre - [half, half, 0], centre + [half, half, 0]])
        lims[:, 2] = [both[:, 2].min(), both[:, 2].max() + 1e-3]
        for j, (mesh, who) in enumerate(((gt, "ground truth"), (gen, ev.method))):
            ax = fig.add_subplot(3, 2, 2 * i + j + 1, projection="3d")
            if mesh is None:
                ax.set_axis_off()
                continue
            _draw_mesh(ax, mesh, lims, f"{label}: {row['id'][:40]}\n{who}"
                       + (f" — RMSE {row['rmse']:.2f} m" if j else ""))
    if not picks:
        fig.text(0.5, 0.5, "no matched buildings", ha="center")
    fig.subplots_adjust(left=0.02, right=0.98, top=0.95, bottom=0.02, hspace=0.15, wspace=0.02)
    return _save(fig, path)


# --------------------------------------------------------------------------- all figures


def evaluation_figures(results: dict[str, Any], out_dir: str | Path,
                       maps_for: Sequence[str] | None = None) -> list[str]:
    """Every figure of one or more methods' evaluations; returns the written paths.

    ``maps_for`` limits the footprint maps to these methods (all by default).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [rmse_histogram(results, out / "rmse-histogram.png")]
    for method, ev in results.items():
        if maps_for is not None and method not in maps_for:
            continue
        for area in ev.areas:
            written.append(footprint_map(ev, area, out / f"map-{_slug(method)}-{_slug(area)}.png"))
        written.append(renders(ev, out / f"renders-{_slug(method)}.png"))
    return written
