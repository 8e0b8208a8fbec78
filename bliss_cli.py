"""`bliss`: the one command-line entry point of the BLiSS pipeline.

Run `bliss --help` for the commands and `bliss COMMAND --help` for each one's options.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent


def data_root() -> Path:
    """Where templates and caches live: $BLISS_DATA_DIR, or the project's data/ folder."""
    return Path(os.environ.get("BLISS_DATA_DIR", PROJECT_ROOT / "data"))


def _setup_caches() -> None:
    from bliss_core.anny_body import default_cache_dirs

    default_cache_dirs(data_root() / "cache")


def _template(force: bool = False):
    _setup_caches()
    from bliss_core.template_build import ensure_template

    return ensure_template(data_root(), force=force)


def cmd_template_build(args) -> int:
    t = time.perf_counter()
    template, manifest, built = _template(force=args.force)
    verb = "built" if built else "up to date (inputs unchanged; --force rebuilds)"
    print(f"template {template.name} {verb}: {template.n_verts} vertices, {len(template.faces)} faces, "
          f"{template.n_joints} joints, joint regressor held-out error {manifest['regressor_heldout_mean_mm']:.3f} mm "
          f"mean ({time.perf_counter() - t:.1f} s)")
    return 0


def cmd_template_export(args) -> int:
    import numpy as np
    import trimesh

    from bliss_core.template import template_arrays

    template, _, _ = _template()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mesh_path = out / f"{template.name}.ply"
    trimesh.Trimesh(template.verts, template.faces, process=False).export(mesh_path)
    arrays_path = out / f"{template.name}.npz"
    np.savez_compressed(arrays_path, **template_arrays(template))
    print(f"wrote {mesh_path} (canonical mesh, template vertex order) and {arrays_path} (verts, faces, weights, "
          f"bone_names, parents, a_pose, joint_regressor_* and from_anny_* as CSR arrays: "
          f"from_anny maps Anny's 13,718 vertices to the template)")
    return 0


def cmd_init(args) -> int:
    from bliss_core.workspace import Workspace

    ws = Workspace.create(args.workspace)
    print(f"workspace ready at {ws.root} (drop scans into {ws.inbox_dir} or run `bliss ingest`)")
    return 0


def cmd_synth(args) -> int:
    from bliss_core.synth import synthesize_collection

    template, _, _ = _template()
    summary = synthesize_collection(Path(args.workspace), template, args.preset, args.seed,
                                    progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    return 0


def cmd_ingest(args) -> int:
    from bliss_core.workspace import Workspace, inbox_files, ingest_files

    ws = Workspace.open(args.workspace)
    files = args.files or inbox_files(ws)
    records = ingest_files(ws, files, split=args.split, units=args.units, up_axis=args.up_axis,
                           move=not args.copy)
    for r in records:
        reason = f"[{r['reason']}] " if r["reason"] else ""
        print(f"{r['status']:12s} {r['scan_id'] or '-':24s} {reason}{r['message']}")
    return 0 if all(r["status"] != "quarantined" for r in records) else 3


def cmd_scans(args) -> int:
    from bliss_core import tables
    from bliss_core.workspace import Workspace

    ws = Workspace.open(args.workspace)
    df = tables.read_table(ws.table_path("scans"), tables.SCANS)
    if df.empty:
        print("no scans yet")
        return 0
    print(df.groupby(["split", "status"]).size().to_string())
    bad = df[df.status != "ok"]
    for row in bad.itertuples():
        print(f"quarantined: {row.path} ({row.reason})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="bliss",
        description="BLiSS: register raw 3D body scans to a template and grow a body shape space from a few "
                    "manual registrations. Data (templates, caches) lives in $BLISS_DATA_DIR (default: the "
                    "project's data/ folder); each scan collection lives in a workspace folder.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    t = sub.add_parser("template", help="build or export the body template (anny-7k)")
    tsub = t.add_subparsers(dest="template_command", required=True, metavar="ACTION")
    b = tsub.add_parser("build", help="build the anny-7k template from Anny (cached; rebuilt only when its "
                                      "inputs change)")
    b.add_argument("--force", action="store_true", help="rebuild even if the cached template is current")
    b.set_defaults(func=cmd_template_build)
    e = tsub.add_parser("export", help="write the template mesh (PLY, vertex order kept) and its arrays, "
                                       "including the from_anny map, for outside tools",
                        description="Write OUT/anny-7k.ply (canonical mesh, template vertex order) and OUT/anny-7k.npz "
                                    "(verts, faces, weights, skeleton, A-pose, joint regressor, and from_anny: the "
                                    "sparse V x 13718 map that puts any Anny mesh into template topology).")
    e.add_argument("out", help="output folder")
    e.set_defaults(func=cmd_template_export)

    i = sub.add_parser("init", help="create an empty workspace folder")
    i.add_argument("workspace")
    i.set_defaults(func=cmd_init)

    s = sub.add_parser("synth", help="generate a synthetic scan collection with ground truth into a workspace "
                                     "(deterministic for a seed; resumes where it stopped)")
    s.add_argument("workspace")
    s.add_argument("--preset", choices=["tiny", "small", "paper"], default="small",
                   help="tiny: 26 scans of 20k points (tests); small: 20/20/30/100 (demo); "
                        "paper: 100/100/229/800 (the paper's protocol)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_synth)

    g = sub.add_parser("ingest", help="validate scan files and bring them into a workspace; bad files are "
                                      "quarantined with their reason, never deleted")
    g.add_argument("workspace")
    g.add_argument("files", nargs="*", help="scan files (PLY, OBJ, STL, OFF, XYZ, PTS, NPZ); default: the inbox")
    g.add_argument("--split", default="unregistered")
    g.add_argument("--units", choices=["m", "mm"], help="override unit detection")
    g.add_argument("--up-axis", choices=["y", "z"], help="override up-axis detection")
    g.add_argument("--copy", action="store_true", help="copy instead of moving the files")
    g.set_defaults(func=cmd_ingest)

    c = sub.add_parser("scans", help="summarize a workspace's scans table")
    c.add_argument("workspace")
    c.set_defaults(func=cmd_scans)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from bliss_core.errors import BlissError

    try:
        return args.func(args)
    except BlissError as exc:
        print(f"bliss: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
