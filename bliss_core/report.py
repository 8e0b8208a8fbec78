"""Rendering: pictures and markdown of the round and benchmark reports, off-screen with matplotlib (Agg), and
meshes written as PLY; no Prefect here.

Meshes are drawn orthographically along the canonical depth axis (y; z up, x across), as flat-shaded
triangles sorted back to front (painter's algorithm) with the faces turned away from the viewer left out.
Every function returns PNG bytes.

Dimension letters: V vertices, F faces, K components.
"""

from __future__ import annotations

import io
import math
import platform
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from bliss_core.selection import describe_threshold, score_accepted

__all__ = ["machine_info", "markdown_table", "render_error_maps", "render_histogram_png", "render_histograms",
           "render_lines", "render_scans_png", "render_shape_modes", "write_round_report", "write_mesh_ply"]


UNIT_PER_CM = {"cm": 1.0, "mm": 10.0}
"""A length in centimetres times this is the length in the unit (`TemplateProfile.report_unit`)."""


def _figure(width: float, height: float):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=100)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _draw_mesh(ax, verts: np.ndarray, faces: np.ndarray, face_values: np.ndarray | None = None, *, back: bool = False,
               cmap=None, norm=None) -> None:
    """Flat-shaded mesh seen along -y (front) or +y (back, mirrored so the body's left stays left of its right)."""
    from matplotlib.collections import PolyCollection

    v = np.asarray(verts, np.float64)
    tri = v[faces]  # (F, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    toward = np.array([0.0, 1.0 if back else -1.0, 0.0])  # from the body to the viewer
    facing = normals @ toward
    visible = facing > 0
    depth = tri[:, :, 1].mean(axis=1) * (1.0 if back else -1.0)  # larger: nearer the viewer
    order = np.argsort(depth[visible])
    idx = np.flatnonzero(visible)[order]
    xy = tri[idx][:, :, [0, 2]]  # (F', 3, 2): x across, z up
    if back:
        xy[:, :, 0] *= -1.0
    shade = 0.35 + 0.65 * facing[idx]
    if face_values is None:
        colors = np.stack([0.75 * shade, 0.78 * shade, 0.85 * shade, np.ones_like(shade)], axis=1)
    else:
        colors = cmap(norm(face_values[idx]))
        colors[:, :3] *= shade[:, None]
    ax.add_collection(PolyCollection(xy, facecolors=colors, edgecolors="none"))
    ax.set_xlim(xy[..., 0].min() - 0.02, xy[..., 0].max() + 0.02)
    ax.set_ylim(xy[..., 1].min() - 0.02, xy[..., 1].max() + 0.02)
    ax.set_aspect("equal")
    ax.axis("off")


def render_histogram_png(series: Mapping[str, Sequence[float]], *, xlabel: str, title: str,
                         vline: float | None = None, vline_label: str = "") -> bytes:
    """A PNG (bytes) of overlaid histograms, one per named series (e.g. v2v of PCA only and PCA + deformer),
    with an optional vertical line (e.g. the threshold) at `vline`; missing and non-finite values left out."""
    fig = _figure(5.0, 3.0)
    ax = fig.subplots()
    values = {k: np.asarray([v for v in vs if v is not None and math.isfinite(v)]) for k, vs in series.items()}
    finite = [v for v in values.values() if v.size]
    if finite:
        allv = np.concatenate(finite)
        bins = np.linspace(float(allv.min()), float(allv.max()) + 1e-9, 16)
        for label, v in values.items():
            if v.size:
                ax.hist(v, bins=bins, alpha=0.55, label=f"{label} (median {np.median(v):.2f})")
    if vline is not None and math.isfinite(vline):
        ax.axvline(vline, color="k", linestyle="--", label=vline_label or f"{vline:.2f}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("scans")
    ax.set_title(title, fontsize=10)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _png(fig)


def write_mesh_ply(path: Path, verts, faces) -> Path:
    """A mesh (V, 3) vertices, (F, 3) faces in template vertex order (trimesh, process=False), as binary PLY,
    written atomically."""
    import trimesh

    from bliss_core.tables import atomic_open

    data = trimesh.Trimesh(np.asarray(verts, np.float64), np.asarray(faces), process=False).export(file_type="ply")
    with atomic_open(path) as f:
        f.write(data)
    return Path(path)


def render_error_maps(verts_by_title: Mapping[str, np.ndarray], errors_by_title: Mapping[str, np.ndarray], faces,
                      *, title: str, vmax_cm: float | None = None, unit: str = "cm") -> bytes:
    """One column per entry (e.g. per round): the mesh (V, 3) coloured by its per-vertex error (V,) in cm,
    front view above and back view below, with one shared colour scale; labelled in `unit` ("cm" or "mm")."""
    from matplotlib import cm, colors

    faces = np.asarray(faces)
    names = list(verts_by_title)
    errs = {n: UNIT_PER_CM[unit] * np.asarray(errors_by_title[n], np.float64) for n in names}
    vmax = (vmax_cm and UNIT_PER_CM[unit] * vmax_cm) or max(float(np.percentile(e, 98)) for e in errs.values()) or 1.0
    norm = colors.Normalize(0.0, vmax)
    cmap = cm.get_cmap("inferno") if hasattr(cm, "get_cmap") else __import__("matplotlib").colormaps["inferno"]
    fig = _figure(2.2 * len(names) + 0.8, 6.4)
    axes = fig.subplots(2, len(names), squeeze=False)
    for j, name in enumerate(names):
        face_err = errs[name][faces].mean(axis=1)  # (F,) mean of the corners
        for i, back in enumerate((False, True)):
            _draw_mesh(axes[i, j], verts_by_title[name], faces, face_err, back=back, cmap=cmap, norm=norm)
        axes[0, j].set_title(f"{name}\nmean {errs[name].mean():.2f} {unit}", fontsize=9)
    fig.subplots_adjust(left=0.02, right=0.86, top=0.88, bottom=0.02, wspace=0.05, hspace=0.05)
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), cax=fig.add_axes([0.89, 0.2, 0.02, 0.6]),
                 label=f"vertex error ({unit})")
    fig.suptitle(title, fontsize=10)
    return _png(fig)


def render_shape_modes(mean: np.ndarray, components: np.ndarray, stddev: np.ndarray, faces, *, n_modes: int = 3,
                       title: str = "") -> bytes:
    """The mean +- 2 standard deviations along the first `n_modes` components (rows), front view."""
    faces = np.asarray(faces)
    mean = np.asarray(mean, np.float64)
    n_modes = min(n_modes, len(stddev))
    fig = _figure(7.5, 3.2 * n_modes)
    axes = fig.subplots(n_modes, 3, squeeze=False)
    for k in range(n_modes):
        direction = np.asarray(components[k], np.float64).reshape(mean.shape)  # (3V,) -> (V, 3), vertex-major
        for j, c in enumerate((-2.0, 0.0, 2.0)):
            _draw_mesh(axes[k, j], mean + c * float(stddev[k]) * direction, faces)
            rms_cm = 100 * float(stddev[k]) / math.sqrt(len(mean))  # sd of ||x||, per vertex (RMS)
            axes[k, j].set_title(f"component {k + 1}: {c:+.0f} sd" if c else f"component {k + 1}: mean "
                                 f"(1 sd = {rms_cm:.2f} cm RMS per vertex)", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _png(fig)


def render_histograms(panels: Mapping[str, Mapping[str, Sequence[float]]], *, xlabel: str, title: str) -> bytes:
    """One histogram panel per entry of `panels` (e.g. per round), each overlaying its named series, with
    shared bins."""
    finite = [np.asarray(v, float) for series in panels.values() for v in series.values()]
    finite = [v[np.isfinite(v)] for v in finite]
    allv = np.concatenate([v for v in finite if v.size] or [np.zeros(1)])
    bins = np.linspace(float(allv.min()), float(allv.max()) + 1e-9, 16)
    fig = _figure(3.2 * max(1, len(panels)), 3.0)
    axes = fig.subplots(1, max(1, len(panels)), squeeze=False)[0]
    for ax, (name, series) in zip(axes, panels.items()):
        for label, values in series.items():
            v = np.asarray(values, float)
            v = v[np.isfinite(v)]
            if v.size:
                ax.hist(v, bins=bins, alpha=0.55, label=f"{label} (mean {v.mean():.2f})")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(xlabel)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    axes[0].set_ylabel("scans")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _png(fig)


def render_lines(series: Mapping[str, tuple[Sequence[float], Sequence[float]]], *, xlabel: str, ylabel: str,
                 title: str) -> bytes:
    """Line plot with markers: {label: (x values, y values)}."""
    fig = _figure(5.0, 3.2)
    ax = fig.subplots()
    for label, (x, y) in series.items():
        ax.plot(list(x), list(y), marker="o", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if series:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _png(fig)


def _cell(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            return "n/a"
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def length_in(cm, unit: str):
    """A length in centimetres in `unit` (None and NaN stay what they are)."""
    return None if cm is None else UNIT_PER_CM[unit] * cm


def in_unit(rows: Sequence[Mapping], unit: str) -> list[dict]:
    """Copies of table rows for display, their centimetre columns (`*_cm`, names kept) in `unit`."""
    f = UNIT_PER_CM[unit]
    return [{k: v * f if k.endswith("_cm") and isinstance(v, (int, float)) and not isinstance(v, bool) else v
             for k, v in r.items()} for r in rows]


def workspace_unit(ws) -> str:
    """The unit in which lengths of workspace `ws` are shown: its template's (`TemplateProfile.report_unit`)."""
    from bliss_core.template_profile import profile_of
    from bliss_core.workspace import workspace_template

    return profile_of(workspace_template(ws)).report_unit


def unit_headers(columns: Sequence[str], unit: str) -> list[str]:
    """Column names for display beside `in_unit`: a centimetre column `x_cm` shown as `x_<unit>`."""
    return [c[:-2] + unit if c.endswith("_cm") else c for c in columns]


def markdown_table(rows: Sequence[Mapping], columns: Sequence[str] | None = None,
                   headers: Sequence[str] | None = None) -> str:
    """A markdown table of dict rows (floats to 3 decimals, NaN and None as n/a)."""
    if not rows:
        return "(no rows)"
    columns = list(columns or rows[0].keys())
    headers = list(headers or columns)
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(_cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one), for the machine line of every figure."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown cpu"


def _missing(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def _fmt(v, unit: str) -> str:
    return "n/a" if _missing(v) else f"{v:.2f} {unit}"


def _fmt_rho(v) -> str:
    return "n/a" if _missing(v) else f"{v:+.2f}"


LISTED_PENDING = 10
"""A round's report names at most this many of the scans it left pending, the worst scores first."""


def _left_pending(scores: Sequence[Mapping], th: Mapping) -> str:
    """"; left pending for the next round: scan-a (10.83 mm), ..." for the scans a round did not accept
    (`selection.score_accepted`), the unscored then the worst scores first, or ""."""
    score = lambda s: float(s.get("chamfer_mm", math.nan))  # noqa: E731
    left = [s for s in scores if not score_accepted(s, th["threshold_mm"])]
    if not left:
        return ""
    left.sort(key=lambda s: score(s) if math.isfinite(score(s)) else math.inf, reverse=True)  # unscored first
    named = ", ".join(f"{s['scan_id']} ({_fmt(score(s), 'mm')}"
                      + (f", {s['status']}" if s.get("status", "ok") != "ok" else "") + ")"
                      for s in left[:LISTED_PENDING])
    more = f" and {len(left) - LISTED_PENDING} more (tables/scores.parquet)" if len(left) > LISTED_PENDING else ""
    return f"; left pending for the next round: {named}{more}"


def write_round_report(ws, number: int, row: Mapping, th: Mapping, scores: Sequence[Mapping],
                       model: Mapping) -> tuple[str, list[tuple[str, bytes]]]:
    """reports/round-NNN.md and its histograms (PNG) for a committed round of workspace `ws`: its `rounds` row,
    threshold record, scores and model record (`retrain_deformer`'s: model_version, n_pairs). Returns (markdown
    body, [(name, png bytes)])."""
    from bliss_core import tables
    from bliss_core.round_store import round_config

    model_version = model["model_version"]
    registered = f"PCA + {round_config(ws, number).deformer} + final fit"
    unit = workspace_unit(ws)  # a head's errors are a few mm
    per_cm = UNIT_PER_CM[unit]
    length = lambda key: _fmt(length_in(row[key], unit), unit)  # noqa: E731
    evals = tables.read_table(ws.table_path("evaluations"), tables.EVALUATIONS)
    evals = evals[(evals["round"] == number) & (evals["model_version"] == model_version)]
    images = []
    if len(evals):
        png = render_histogram_png({"PCA only": per_cm * evals["v2v_centred_pca_cm"],
                                    registered: per_cm * evals["v2v_centred_cm"]},
                                   xlabel=f"v2v, centred ({unit})", title=f"round {number}: held-out v2v error")
        (ws.reports_dir / f"round-{number:03d}-v2v.png").write_bytes(png)
        images.append(("held-out v2v", png))
    png = render_histogram_png({"candidates": [s["chamfer_mm"] for s in scores]}, xlabel="Chamfer to the scan (mm)",
                               title=f"round {number}: scores of the pending scans", vline=th["threshold_mm"],
                               vline_label=f"threshold {th['threshold_mm']:.2f} mm")
    (ws.reports_dir / f"round-{number:03d}-scores.png").write_bytes(png)
    images.append(("scores and threshold", png))
    cap = f" (capped at the ceiling of {th['ceiling_mm']:g} mm)" if th.get("capped") else ""
    body = "\n".join([
        f"# BLiSS round {number}",
        "",
        f"- shape space of {row.get('k')} components built from **{row['n_pca']}** registrations; deformation model "
        f"from {model.get('n_pairs', row['n_deform'])} pairs ({row['n_deform']} of R_DEFORM)",
        f"- **{row['n_accepted']}** of {row['n_pending']} pending scans accepted" + _left_pending(scores, th),
        f"- threshold: **{_fmt(th['threshold_mm'], 'mm')}** = "
        + (describe_threshold(th) if th.get("n_scores") else "none (no scan was scored)") + cap,
        f"- held-out v2v (the paper's, centred): PCA only {length('v2v_centred_pca_cm')}, {registered} "
        f"{length('v2v_centred_cm')}; posed registration in the scan's frame {length('posed_v2v_cm')}; raw "
        f"canonical {length('v2v_pca_cm')} / {length('v2v_cm')}"
        + (f" over {len(evals)} scans" if len(evals) else ""),
        f"- how the score ranks registrations by their true error (Spearman of the score with the centred v2v "
        f"over the held-out scans): {_fmt_rho(row.get('score_spearman'))}; g's fit Chamfer "
        f"{_fmt_rho(row.get('fit_score_spearman'))}",
        f"- model version `{model_version}`",
        f"- seconds: PCA {row['seconds_pca']:.1f}, deformation {row['seconds_deform']:.1f}, registering "
        f"{row['seconds_register']:.1f}, total {row['seconds_total']:.1f}",
        "",
    ])
    files = "\n".join(f"![{name}](round-{number:03d}-{'v2v' if 'v2v' in name else 'scores'}.png)"
                      for name, _ in images)
    (ws.reports_dir / f"round-{number:03d}.md").write_text(body + "\n" + files + "\n")
    return body, images


def machine_info(project_root: Path | None = None) -> dict:
    """What a measurement ran on: CPU model, cores, load average (1, 5, 15 min), Python and torch versions, the
    git commit of `project_root` (default: this project; "with uncommitted changes" when dirty) and the UTC date."""
    import os
    import subprocess

    from bliss_core.round_store import utc_now

    root = Path(project_root or Path(__file__).resolve().parents[1])
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "", ""
    import torch

    return dict(cpu=cpu_model(), cores=os.cpu_count(), load_average=[round(x, 2) for x in os.getloadavg()],
                python=platform.python_version(), torch=torch.__version__,
                commit=(commit + (" (with uncommitted changes)" if dirty else "")) or "unknown",
                date=utc_now())


def render_scans_png(scans, path, *, color_by: str = "depth", max_points: int = 20_000, point_size: float = 0.3,
                     panel_inches: tuple[float, float] = (3.0, 5.0), dpi: int = 110) -> Path:
    """Draw a few scans side by side, front view (x right, z up, seen from -y), and save a PNG.

    scans: list of (points (P,3), title) or (points, title, head_ids (P,)). color_by: "depth" (y, nearer
    points drawn on top) or "head" (needs head_ids). Each scan is thinned to max_points by a regular stride.
    Returns the path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from bliss_core.errors import ConfigError

    if color_by not in ("depth", "head"):
        raise ConfigError(f"render_scans_png: color_by must be 'depth' or 'head', got {color_by!r}")
    if not scans:
        raise ConfigError("render_scans_png: no scans to draw")
    fig = Figure(figsize=(panel_inches[0] * len(scans), panel_inches[1]), dpi=dpi)
    FigureCanvasAgg(fig)
    for i, item in enumerate(scans):
        _draw_panel(fig.add_subplot(1, len(scans), i + 1), item, color_by, max_points, point_size)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path


def _draw_panel(ax, item, color_by, max_points, point_size):
    from bliss_core.errors import ConfigError

    points, title, head_ids = (tuple(item) + (None,))[:3]
    points = np.asarray(points)
    index = np.unique(np.linspace(0, len(points) - 1, min(max_points, len(points))).astype(np.int64))
    if color_by == "head":
        if head_ids is None:
            raise ConfigError(f"render_scans_png: color_by='head' needs (points, title, head_ids) for {title!r}")
        colour, cmap = np.asarray(head_ids)[index], "tab20"
    else:
        index = index[np.argsort(-points[index, 1], kind="stable")]  # far (large y) first, near on top
        colour, cmap = points[index, 1], "viridis_r"
    p = points[index]
    ax.scatter(p[:, 0], p[:, 2], c=colour, s=point_size, cmap=cmap, linewidths=0, rasterized=True)
    ax.set_aspect("equal")
    ax.set_title(f"{title}\n{len(points):,} points", fontsize=8)
    ax.set_xlabel("x (m)", fontsize=7)
    ax.set_ylabel("z (m)", fontsize=7)
    ax.tick_params(labelsize=6)
