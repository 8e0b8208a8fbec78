"""Table 3 analogue: generic Anny shape spaces against BLiSS's round-1 space, fitted to the eval scans (one thread).

    .venv/bin/python -m benchmarks.bm_generic [--workspace data/demo] [--scans 30] [--bodies 4000] [--ks 11,30]
                                              [--ages 0,90] [--json OUT]

BLiSS's space: a PCA (k = 11) of the `registered_pca` manual registrations (round 1 of a bootstrap). The generic
spaces (`bliss_core.generic_space`): PCAs (each k of --ks) of --bodies random Anny bodies from Anny's own phenotype
distribution (morphological ages --ages, Anny's 0-90 y by default), with local changes and without, built once and
cached under DATA_ROOT/cache/generic_spaces/. Every space is fitted to the first --scans eval scans with the same
g + final fit (a round's per-scan path without a deformer, BlissConfig defaults); the per-scan figures are kept in
DATA_ROOT/benchmarks/generic/fits.parquet, so a rerun reuses them.

Columns (means over the scans, cm unless said): v2v of the final registration, centred (the paper's v2v; also
its median) and raw; v2p; posed v2v in the scan's frame; g's X0 (centred v2v); the floor (the true canonical body
projected on the space: what no fit in it can beat; it also checks that the truths and the generic bodies share
their frame); seconds per scan (median) and the ratio of the centred v2v to BLiSS's.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks.common import PROJECT, machine  # noqa: E402
from bliss_core import tables  # noqa: E402
from bliss_core.anny_body import ANNY_AGES, default_cache_dirs  # noqa: E402
from bliss_core.config import BlissConfig, data_root  # noqa: E402
from bliss_core.generic_space import (DEFAULT_BODIES, GenericSpaceSpec, default_cache_dir,  # noqa: E402
                                      fit_spaces_to_scans, generic_spaces, summarize_fits)
from bliss_core.shape_space import fit_shape_space  # noqa: E402
from bliss_core.template import load_template  # noqa: E402
from bliss_core.template_build import template_path  # noqa: E402
from bliss_core.threads import set_compute_threads  # noqa: E402
from bliss_core.workspace import Workspace  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workspace", default=str(PROJECT / "data" / "demo"))
    p.add_argument("--scans", type=int, default=30, help="eval scans (the first N by id)")
    p.add_argument("--bodies", type=int, default=DEFAULT_BODIES, help="random Anny bodies per generic space")
    p.add_argument("--ks", default="11,30", help="components of the generic spaces")
    p.add_argument("--ages", default=",".join(f"{a:g}" for a in ANNY_AGES),
                   help="morphological ages (years) of the generic bodies: youngest,oldest")
    p.add_argument("--json", type=Path, help="also write the table here")
    args = p.parse_args()
    set_compute_threads(1)
    default_cache_dirs(data_root() / "cache")
    ks = [int(k) for k in args.ks.split(",")]
    ages = tuple(float(a) for a in args.ages.split(","))
    cfg = BlissConfig()
    template = load_template(template_path(data_root()))
    ws = Workspace.open(args.workspace)
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    regs = tables.read_table(ws.table_path("registrations"), tables.REGISTRATIONS)
    manual = regs[regs.source == "manual"].set_index("scan_id")
    ok = scans[scans.status == "ok"]
    pca_ids = sorted(ok.scan_id[ok.split == "registered_pca"])
    eval_ids = sorted(ok.scan_id[ok.split == "eval"])[: args.scans]

    bliss = fit_shape_space(tables.stack_verts(manual.loc[pca_ids, "verts"]).astype(np.float64), k=cfg.k)
    spaces = {f"BLiSS round 1 ({len(pca_ids)} manual registrations)": bliss}
    for scale in (0.5, 0.0):
        spec = GenericSpaceSpec(n_bodies=args.bodies, local_change_scale=scale, ages=ages)
        for k, space in generic_spaces(template, spec, ks, default_cache_dir(), log=print).items():
            spaces[f"{spec.label}, k = {k}"] = space
    print("# machine:", machine(), "; threads: 1")
    print(f"# {args.workspace}: {len(eval_ids)} eval scans; g + final fit with BlissConfig defaults "
          f"(config {cfg.replace(deformer='none').digest()})")
    results = data_root() / "benchmarks" / "generic" / "fits.parquet"
    rows = fit_spaces_to_scans(template, spaces, cfg, ws, eval_ids, results, log=print)
    table = summarize_fits(rows, list(spaces))
    base = table[0]["v2v_cm"]
    print(f"\n# {len(eval_ids)} eval scans; means, cm (per-scan rows in {results})")
    print(f"{'space':62s} {'N':>5s} {'k':>3s} {'v2v':>6s} {'median':>6s} {'raw':>6s} {'v2p':>6s} {'posed':>6s} "
          f"{'g X0':>6s} {'floor':>6s} {'s/scan':>6s} {'/BLiSS':>6s}")
    for r in table:
        print(f"{r['space']:62s} {r['n_train']:5d} {r['k']:3d} {r['v2v_cm']:6.2f} {r['v2v_median_cm']:6.2f} "
              f"{r['v2v_raw_cm']:6.2f} {r['v2p_cm']:6.2f} {r['posed_v2v_cm']:6.2f} {r['v2v_g_cm']:6.2f} "
              f"{r['floor_v2v_cm']:6.2f} {r['seconds']:6.2f} {r['v2v_cm'] / base:6.2f}")
    if args.json:
        args.json.write_text(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
