"""Projection g(S) on the tails: very tall and very short, heavy and thin bodies, scanned by layouts the
presets do not use, at any yaw. One thread.

    .venv/bin/python -m benchmarks.bm_tails [--bodies NAME,...] [--layouts NAME,...] [--set NAME=VALUE ...]

Shape space: PCA (k=11) of the demo workspace's `registered_pca` truths (round 1's space, as bm_fit builds it).
Bodies: Anny adults with chosen gender, weight and standing height (the height phenotype is searched to hit
the height), local changes and pose drawn as the synthetic collections draw them; each body is scanned by each
layout at a yaw drawn uniformly (seeded), the scan put into the pipeline frame as the ingest does (floor at
the 0.1 percentile of z), and projected. Per scan: height, layout, yaw, fit Chamfer, the fit's converged flag,
seconds, posed v2v against the truth in the pipeline frame (all vertices, arms, legs), the worst limb's share
of vertices nearest another part of the truth (capt%), and FAIL with its reasons: the fit Chamfer over the
fit's ceiling ("chamfer"), a limb captured by another part (capt% over CAPTURE_FAIL: "captured"), or a limb's
posed v2v over ARM_LEG_FAIL_CM ("limb-off", which also catches a limb in its place but far too short).
Scans are cached in $BLISS_DATA_DIR/cache/bm_tails (the body generator is slow to load).
"""

import argparse
import ast
import dataclasses
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from benchmarks.common import PROJECT, machine  # noqa: E402

DATA = Path(os.environ.get("BLISS_DATA_DIR", PROJECT / "data"))
ARM_LEG_FAIL_CM = 6.0  # a limb whose posed v2v exceeds this is off (wrong part, or far too short or long)
CAPTURE_FAIL = 0.25  # a limb with more of its vertices nearest another part of the truth is captured by it

# name: (gender 0 male / 1 female, weight phenotype, standing height m)
BODIES = {
    "m210thin": (0.0, 0.1, 2.10),
    "m205heavy": (0.0, 0.9, 2.05),
    "m200": (0.0, 0.5, 2.00),
    "m190heavy": (0.0, 0.8, 1.90),
    "m175": (0.0, 0.5, 1.75),
    "f180thin": (1.0, 0.1, 1.80),
    "f160": (1.0, 0.5, 1.60),
    "f145thin": (1.0, 0.1, 1.45),
    "f145heavy": (1.0, 0.9, 1.45),
}

# name: ScannerConfig overrides (the presets use the default 4 towers of 8 heads at 45/135/225/315 degrees)
LAYOUTS = {
    "default": {},
    "3tower": dict(tower_azimuths_deg=(90.0, 210.0, 330.0), heads_per_tower=6),
    "6tower": dict(tower_azimuths_deg=(0.0, 60.0, 120.0, 180.0, 240.0, 300.0), heads_per_tower=10,
                   head_height_range_m=(0.1, 2.2)),
    "4x4noisy": dict(tower_azimuths_deg=(0.0, 90.0, 180.0, 270.0), heads_per_tower=4, noise_mm=(6.0, 10.0)),
    "2tower": dict(tower_azimuths_deg=(70.0, 250.0), heads_per_tower=8, tower_radius_m=1.6),
}


def height_of(canonical_verts: np.ndarray) -> float:
    """Standing height (m) of a canonical T-posed body: its vertical extent."""
    return float(np.ptp(canonical_verts[:, 2]))


def make_shapes(bodies, names, seed):
    """BodyShapes of the named bodies: local changes as the collections draw them, gender, weight and age set,
    the height phenotype searched so that the standing height is the target."""
    from bliss_core.anny_body import BodyShapes

    base = bodies.sample_shapes(len(names), seed)
    labels = bodies.phenotype_labels
    phen = base.phenotypes.copy()
    for i, n in enumerate(names):
        gender, weight, _ = BODIES[n]
        phen[i, labels.index("gender")] = gender
        phen[i, labels.index("weight")] = weight
        phen[i, labels.index("age")] = 0.8
    return bodies.with_heights(BodyShapes(phen, base.local_changes), [BODIES[n][2] for n in names])


def generate(template, names, layouts, seed, cache: Path):
    """{(body, layout): dict(points (pipeline frame), canonical, posed (pipeline frame), yaw_deg, height)}."""
    from bliss_core.scan_io import _pipeline_transform, transform_points
    from bliss_core.template_profile import BODY

    out, todo = {}, []
    for n in names:
        for lay in layouts:
            path = cache / f"{n}-{lay}-s{seed}.npz"
            if path.exists():
                with np.load(path) as z:
                    out[n, lay] = {k: z[k] for k in z.files}
            else:
                todo.append((n, lay))
    if not todo:
        return out
    from bliss_core.anny_body import AnnyBodies
    from bliss_core.scanner import ScannerConfig, scan_mesh
    from bliss_core.synth import PoseSampling, global_transforms, place_on_floor, sample_pose
    from bliss_core.template_build import body_component

    bodies = AnnyBodies()
    need = sorted({n for n, _ in todo}, key=names.index)
    shapes = make_shapes(bodies, need, seed)
    canon = bodies.canonical(shapes)
    faces = body_component(bodies.canonical(bodies.mean_adult())["verts"][0], bodies.faces)
    cache.mkdir(parents=True, exist_ok=True)
    for n, lay in todo:
        k = need.index(n)
        rng = np.random.default_rng([seed, list(BODIES).index(n), list(LAYOUTS).index(lay)])
        pose = sample_pose(list(template.bone_names), rng)
        transforms = global_transforms(pose, canon["joints"][k], template.parents)
        posed = bodies.posed(shapes.subset([k]), canon["bone_poses"][k:k + 1], transforms)[0]
        shift = place_on_floor(posed, rng, PoseSampling().placement_sd_m)
        posed = posed + shift
        scan = scan_mesh(posed, faces, ScannerConfig(**LAYOUTS[lay]), rng)
        matrix, _, _ = _pipeline_transform(scan.points.astype(np.float64), Path(n), None, None,
                                           BODY.scan_height_range_m)
        item = dict(points=transform_points(matrix, scan.points).astype(np.float32),
                    canonical=(template.from_anny @ canon["verts"][k]).astype(np.float32),
                    posed=transform_points(matrix, template.from_anny @ posed).astype(np.float32),
                    yaw_deg=np.degrees(pose[2]), height=height_of(template.from_anny @ canon["verts"][k]))
        np.savez(cache / f"{n}-{lay}-s{seed}.npz", **item)
        out[n, lay] = item
    return out


def captured(fit_posed, truth_posed, mask, parts) -> float:
    """Fraction of the fit's vertices in `mask` (a limb) whose nearest truth vertex belongs to another part
    (`parts`: a label per vertex): an arm collapsed onto the torso, a leg on the other leg, a body turned
    round. A limb in its place but too short or long keeps this small (its far end is still nearest itself)."""
    from pykdtree.kdtree import KDTree

    _, nn = KDTree(np.asarray(truth_posed, dtype=np.float64)).query(np.asarray(fit_posed[mask], dtype=np.float64), k=1)
    return float(np.mean(parts[nn] != parts[mask][0]))


def limb_masks(template):
    """(arms, legs) boolean vertex masks: vertices whose heaviest bone lies below an upper arm / upper leg."""
    names, parents = list(template.bone_names), template.parents
    part = []
    for j in range(len(names)):
        a, tag = j, "other"
        while a >= 0:
            if names[a].startswith("upperarm01"):
                tag = "arm"
            elif names[a].startswith("upperleg01"):
                tag = "leg"
            a = int(parents[a]) if a > 0 else -1
        part.append(tag)
    part = np.array(part)[np.asarray(template.weights).argmax(1)]
    return part == "arm", part == "leg", part


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workspace", default=str(DATA / "demo"))
    p.add_argument("--bodies", default=",".join(BODIES))
    p.add_argument("--layouts", default=",".join(LAYOUTS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a FitConfig setting (a Python literal)")
    p.add_argument("--demo", action="store_true",
                   help="instead: project every scan of the workspace outside registered_pca (what round 1 scores) "
                        "and list the fits over 15 mm Chamfer with the body's height")
    args = p.parse_args()
    from bliss_core import tables
    from bliss_core.fit import FitConfig, FitModel, project_scan
    from bliss_core.metrics import per_vertex_error_cm
    from bliss_core.shape_space import fit_shape_space
    from bliss_core.synth import load_truth
    from bliss_core.template import load_template
    from bliss_core.template_build import template_path
    from bliss_core.workspace import Workspace

    print("# machine:", machine(), "; threads: 1")
    template = load_template(template_path(DATA))
    ws = Workspace.open(args.workspace)
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    train = np.stack([load_truth(ws.truth_dir / f"{s}.npz")["canonical_verts"]
                      for s in scans.scan_id[scans.split == "registered_pca"]])
    space = fit_shape_space(train.astype(np.float64), k=11)
    overrides = {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in args.set)}
    cfg = dataclasses.replace(FitConfig(), **overrides)
    model = FitModel(template, space, cfg)
    print(f"# PCA of {len(train)} registered_pca truths of {args.workspace} (k=11); heights "
          f"{min(map(height_of, train)):.2f}-{max(map(height_of, train)):.2f} m; FitConfig overrides {overrides}")
    if args.demo:
        return demo(ws, scans, model, cfg)
    names, layouts = args.bodies.split(","), args.layouts.split(",")
    data = generate(template, names, layouts, args.seed, DATA / "cache" / "bm_tails")
    arms, legs, parts = limb_masks(template)
    parts = np.where(np.asarray(template.verts)[:, 0] > 0, np.char.add(parts, ".L"), np.char.add(parts, ".R"))
    print(f"{'body':10s} {'layout':9s} {'height':>6s} {'yaw':>5s} {'chamf_mm':>8s} {'conv':>4s} {'sec':>5s} "
          f"{'posed_cm':>8s} {'arms_cm':>7s} {'legs_cm':>7s} {'capt%':>5s} {'fit_h':>6s}  verdict")
    rows = []
    for n in names:
        for lay in layouts:
            d = data[n, lay]
            t0 = time.perf_counter()
            r = project_scan(model, d["points"])
            err = per_vertex_error_cm(r.posed, d["posed"])
            capture = max(captured(r.posed, d["posed"], parts == f"{limb}.{side}", parts)
                          for limb in ("arm", "leg") for side in "LR")
            reasons = [why for why, bad in (("chamfer", r.fit_chamfer_mm > cfg.max_fit_chamfer_mm),
                                            ("captured", capture > CAPTURE_FAIL),
                                            ("limb-off", max(err[arms].mean(), err[legs].mean()) > ARM_LEG_FAIL_CM))
                       if bad]
            fail = bool(reasons)
            rows.append(dict(chamfer=r.fit_chamfer_mm, seconds=time.perf_counter() - t0, posed=err.mean(),
                             fail=fail, converged=r.converged))
            print(f"{n:10s} {lay:9s} {float(d['height']):6.3f} {float(d['yaw_deg']):5.0f} {r.fit_chamfer_mm:8.2f} "
                  f"{'yes' if r.converged else 'no':>4s} {rows[-1]['seconds']:5.2f} {err.mean():8.2f} "
                  f"{err[arms].mean():7.2f} {err[legs].mean():7.2f} {100 * capture:5.1f} {height_of(r.x0):6.3f}  "
                  f"{'FAIL ' + ','.join(reasons) if fail else 'ok'}", flush=True)
    v = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    print(f"# {len(rows)} scans: failures {int(v['fail'].sum())}, "
          f"flagged not converged {int((~v['converged']).sum())}; "
          f"median / max fit Chamfer {np.median(v['chamfer']):.2f} / {v['chamfer'].max():.2f} mm; median / max posed "
          f"v2v {np.median(v['posed']):.2f} / {v['posed'].max():.2f} cm; median seconds {np.median(v['seconds']):.2f}")


def demo(ws, scans, model, cfg) -> None:
    from bliss_core.fit import project_scan
    from bliss_core.metrics import posed_v2v_cm
    from bliss_core.synth import load_truth
    from bliss_core.workspace import load_scan

    rows = []
    for sid, split in zip(scans.scan_id, scans.split):
        if split == "registered_pca":
            continue
        scan, gt = load_scan(ws, sid), load_truth(ws.truth_dir / f"{sid}.npz")
        r = project_scan(model, scan.points)
        rows.append(dict(sid=sid, split=split, height=height_of(gt["canonical_verts"]), chamfer=r.fit_chamfer_mm,
                         converged=r.converged, seconds=r.seconds,
                         posed=posed_v2v_cm(r.posed, scan, gt["posed_verts"])))
    print(f"{'scan':11s} {'split':17s} {'height':>6s} {'chamf_mm':>8s} {'conv':>4s} {'posed_cm':>8s}")
    for r in sorted(rows, key=lambda r: -r["chamfer"]):
        if r["chamfer"] > 15.0 or r["posed"] > 3.0:
            print(f"{r['sid']:11s} {r['split']:17s} {r['height']:6.3f} {r['chamfer']:8.2f} "
                  f"{'yes' if r['converged'] else 'no':>4s} {r['posed']:8.2f}")
    v = {k: np.array([r[k] for r in rows]) for k in ("chamfer", "posed", "seconds", "height")}
    tall = v["height"] >= 1.9
    print(f"# {len(rows)} scans: fits over 15 mm {int((v['chamfer'] > 15).sum())}, flagged not converged "
          f"{sum(not r['converged'] for r in rows)}; fit Chamfer median / max {np.median(v['chamfer']):.2f} / "
          f"{v['chamfer'].max():.2f} mm; bodies >= 1.9 m: {int(tall.sum())}, their median fit Chamfer "
          f"{np.median(v['chamfer'][tall]):.2f} mm; posed v2v median / max {np.median(v['posed']):.2f} / "
          f"{v['posed'].max():.2f} cm; median seconds {np.median(v['seconds']):.2f}")


if __name__ == "__main__":
    main()
