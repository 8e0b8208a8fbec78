"""Foundation figures: template build and load, joint regressor, LBS vs Anny, synthetic scan cost.

    .venv/bin/python -m benchmarks.bm_foundation [--cold]

--cold rebuilds the template (the anny cache must exist; a first-ever anny load adds 50-100 s).
"""

import argparse
import subprocess
import sys
import time

import numpy as np

from benchmarks.common import PROJECT, machine, median

DATA = PROJECT / "data"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cold", action="store_true", help="also time a full template rebuild")
    args = p.parse_args()
    print("# machine:", machine())
    from bliss_core.anny_body import default_cache_dirs

    default_cache_dirs(DATA / "cache")
    from bliss_core.template_build import ensure_template, template_path

    if args.cold:
        t = time.perf_counter()
        ensure_template(DATA, force=True, log=lambda *_: None)
        print(f"template build, cold (anny cache warm): {time.perf_counter() - t:.1f} s")
    warm = []
    for _ in range(3):
        t = time.perf_counter()
        template, manifest, built = ensure_template(DATA, log=lambda *_: None)
        warm.append(time.perf_counter() - t)
    print(f"template build, warm (cached, inputs unchanged): median {median(warm):.3f} s")
    code = ("import time; t = time.perf_counter(); from bliss_core.template import load_template; "
            f"load_template({str(template_path(DATA))!r}); print(time.perf_counter() - t)")
    loads = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PROJECT,
                                  check=True).stdout) for _ in range(5)]
    print(f"template load in a fresh process (imports included): median {median(loads):.3f} s")
    print(f"joint regressor, held-out bodies: mean {manifest['regressor_heldout_mean_mm']:.3f} mm, "
          f"p99 {manifest['regressor_heldout_p99_mm']:.2f} mm, max {manifest['regressor_heldout_max_mm']:.2f} mm")

    from bliss_core import skinning
    from bliss_core.anny_body import AnnyBodies
    from bliss_core.scanner import ScannerConfig, scan_mesh
    from bliss_core.synth import global_transforms, sample_pose
    from bliss_core.template_build import body_component

    bodies = AnnyBodies()
    shapes = bodies.sample_shapes(20, seed=31)
    canon = bodies.canonical(shapes)
    rng = np.random.default_rng(0)
    errors, anny_s, scan_s = [], [], []
    faces = body_component(canon["verts"][0], bodies.faces)
    config = ScannerConfig(target_points=100_000)
    for k in range(len(shapes)):
        pose = sample_pose(list(template.bone_names), rng)
        t = time.perf_counter()
        transforms = global_transforms(pose, canon["joints"][k], template.parents)
        posed = bodies.posed(shapes.subset([k]), canon["bone_poses"][k:k + 1], transforms)[0]
        anny_s.append(time.perf_counter() - t)
        ours = skinning.pose_verts(template.from_anny @ canon["verts"][k], pose, template.weights,
                                   template.joint_regressor, template.parents)
        errors.append(np.linalg.norm(ours - template.from_anny @ posed, axis=1) * 1000)
        t = time.perf_counter()
        scan_mesh(posed - [0, 0, posed[:, 2].min()], faces, config, rng)
        scan_s.append(time.perf_counter() - t)
    e = np.concatenate(errors)
    print(f"LBS of the template vs Anny's own posing (20 bodies, perturbed A-poses): mean {e.mean():.2f} mm, "
          f"p99 {np.percentile(e, 99):.1f} mm, max {e.max():.1f} mm")
    print(f"synthetic scan, per scan: posing with anny median {median(anny_s):.3f} s, "
          f"100k-point virtual scan median {median(scan_s):.3f} s")


if __name__ == "__main__":
    main()
