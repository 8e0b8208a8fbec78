"""Pictures and markdown of the benchmark report, off-screen with matplotlib (Agg); no Prefect here.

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

__all__ = ["markdown_table", "render_error_maps", "render_histograms", "render_lines", "render_shape_modes"]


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


def render_error_maps(verts_by_title: Mapping[str, np.ndarray], errors_by_title: Mapping[str, np.ndarray], faces,
                      *, title: str, vmax_cm: float | None = None) -> bytes:
    """One column per entry (e.g. per round): the mesh (V, 3) coloured by its per-vertex error (V,) in cm,
    front view above and back view below, with one shared colour scale."""
    from matplotlib import cm, colors

    faces = np.asarray(faces)
    names = list(verts_by_title)
    errs = {n: np.asarray(errors_by_title[n], np.float64) for n in names}
    vmax = vmax_cm or max(float(np.percentile(e, 98)) for e in errs.values()) or 1.0
    norm = colors.Normalize(0.0, vmax)
    cmap = cm.get_cmap("inferno") if hasattr(cm, "get_cmap") else __import__("matplotlib").colormaps["inferno"]
    fig = _figure(2.2 * len(names) + 0.8, 6.4)
    axes = fig.subplots(2, len(names), squeeze=False)
    for j, name in enumerate(names):
        face_err = errs[name][faces].mean(axis=1)  # (F,) mean of the corners
        for i, back in enumerate((False, True)):
            _draw_mesh(axes[i, j], verts_by_title[name], faces, face_err, back=back, cmap=cmap, norm=norm)
        axes[0, j].set_title(f"{name}\nmean {errs[name].mean():.2f} cm", fontsize=9)
    fig.subplots_adjust(left=0.02, right=0.86, top=0.88, bottom=0.02, wspace=0.05, hspace=0.05)
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), cax=fig.add_axes([0.89, 0.2, 0.02, 0.6]),
                 label="vertex error (cm)")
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
