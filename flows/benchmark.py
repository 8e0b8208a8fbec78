"""`benchmark`: the paper's protocol (DESIGN.md section 1) on a synthetic collection, and its report.

Arms, each a workspace of its own under WORKSPACE/reports/benchmark/arms/<arm> (scans and truth linked, not
copied; tables copied and, for some arms, re-split), run through the ordinary `bootstrap` / `round` flows, so
each resumes where it stopped; a finished arm (arm.json complete, same settings) is skipped:

- pca_njf: BLiSS PCA + NJF (Table 2's "PCA only" row is X0 of this arm's space, as in the paper, which evaluates
  "only the learned PCA space" of BLiSS); pca_only: the loop without a deformer (deformer "none", an ablation the
  paper does not run: its registrations are X0 after the final fit);
- pca_njf_k_grows: BLiSS PCA + NJF with a space that grows with R_PCA (`BlissConfig.k_max`), BLiSS's own
  registrations at weight 0.1 in it (`BlissConfig.bliss_weight`); beyond the paper;
- baseline_displacement / baseline_edge: the loop with the non-rigid baselines in place of NJF (BASELINE 1 / 2);
- full_annotation: every scan but the eval split registered by hand (its ground truth), the unregistered
  ones split evenly between R_PCA and R_DEFORM; one round (the upper bound);
- label_<p>: BLiSS PCA + NJF started from p % of the manual R_PCA and R_DEFORM (the rest become unregistered).

Then the report under WORKSPACE/reports/benchmark/ (report.md, PNG figures, Parquet tables): the Table 2
analogue, per-round v2v histograms and error heat maps of one eval scan (Figure 3), generic Anny shape spaces
fitted beside BLiSS's (Table 3), diversity by farthest-point sampling (Table 4), shape modes (Figure 5), trimesh's
nricp_amberg from the same starting alignment, label efficiency, speed, and the paper's targets met or missed.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from prefect import flow, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE
from prefect.logging import get_run_logger

from bliss_core import tables
from bliss_core.errors import ConfigError, WorkspaceError
from bliss_core.chamfer import kdtree_threads
from bliss_core.config import BlissConfig, data_root
from bliss_core.register import register_points, score_registration
from bliss_core.report import UNIT_PER_CM, machine_info
from bliss_core.round_store import RoundPaths, read_json, utc_now, write_json
from bliss_core.tables import EVALUATIONS
from bliss_core.threads import set_compute_threads
from bliss_core.workspace import Workspace, workspace_template
from flows._runtime import artifact_key, completed_rounds, resolve_template
from flows.bootstrap import bootstrap
from flows.round import round_flow

_NO_CACHE = dict(cache_policy=NO_CACHE, persist_result=False)
PROJECT_ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Scale:
    """How much of the protocol a scale runs."""

    rounds: int
    """Rounds of the main arms (pca_njf, pca_only)."""
    side_rounds: int
    """Rounds of the baseline and label-efficiency arms."""
    config: dict = field(default_factory=dict)
    """BlissConfig settings of every arm."""
    label_fractions: tuple[float, ...] = (0.25, 0.5)
    """Starting shares of the manual registrations (the paper's 25 + 25 and 50 + 50 of 100 + 100)."""
    peer_scans: int | None = 10
    """Eval scans given to the trimesh peer (None: all)."""
    peer_points: int | None = 50_000
    """Scan points given to the peer."""
    peer_steps: tuple | None = None
    """The peer's schedule (None: trimesh's default; see `peers.NricpConfig.steps`)."""
    diversity_pool: int = 5000
    diversity_samples: int = 500
    generic_bodies: int = 4000
    """Random Anny bodies per generic shape space (Table 3 analogue, `generic_space`)."""
    generic_ks: tuple[int, ...] = (11, 30)
    """Components of the generic shape spaces (the paper's 11 and a larger k)."""
    generic_scans: int | None = None
    """Eval scans the shape spaces are fitted to (None: all)."""


SCALES = {
    # tiny: structure only (tests, on two shared cores); shorter fits, a small network, a short peer schedule
    "tiny": Scale(rounds=2, side_rounds=1, label_fractions=(0.5,), peer_scans=1, peer_points=3000,
                  peer_steps=((0.02, 0.0, 0.5, 3), (0.01, 0.0, 0.0, 3)), diversity_pool=300, diversity_samples=50,
                  generic_bodies=40, generic_ks=(8, 16), generic_scans=2,
                  config=dict(k=8, max_workers=2, fit=dict(coarse_iterations=10, fine_iterations=4),
                              njf=dict(width=32, depth=2, code_width=32, n_scan_points=256, n_shape_points=256,
                                       epochs=5))),
    "small": Scale(rounds=3, side_rounds=1, peer_scans=5),
    "paper": Scale(rounds=3, side_rounds=3, peer_scans=None),
}
PRESET_OF = {"tiny": "tiny", "small": "small", "paper": "paper"}

ARM_TITLES = {
    "full_annotation": "FULL ANNOTATION (PCA + NJF on all but the eval set)",
    "baseline_displacement": "BASELINE 1 (small-displacement non-rigid)",
    "baseline_edge": "BASELINE 2 (edge-preserving non-rigid)",
    "pca_only": "BLiSS without a deformer (X0; the loop registers with X0 + final fit)",
    "pca_njf_x0": "BLiSS PCA only (X0 of the PCA + NJF arm's space, the paper's PCA only)",
    "pca_njf": "BLiSS PCA + NJF",
    "pca_njf_k_grows": "BLiSS PCA + NJF, k growing with R_PCA (k_max 60, BLiSS's registrations at weight 0.1)",
}


@dataclass(frozen=True)
class Arm:
    name: str
    setup: str  # "as_is", "full" or "label"
    overrides: dict
    rounds: int
    fraction: float = 1.0

    @property
    def uses_x0(self) -> bool:
        """The arm runs without a deformer: Table 2 scores it on X0."""
        return self.overrides.get("deformer") == "none"


def arms_of(scale: Scale) -> list[Arm]:
    arms = [Arm("pca_njf", "as_is", {}, scale.rounds),  # in the order they run (most needed first)
            Arm("full_annotation", "full", {}, 1),
            Arm("pca_only", "as_is", {"deformer": "none"}, scale.rounds),
            # at weight 1 a large space models BLiSS's registration errors (docs/BENCHMARKS.md)
            Arm("pca_njf_k_grows", "as_is", {"k_max": 60, "bliss_weight": 0.1}, scale.rounds),
            Arm("baseline_displacement", "as_is", {"deformer": "displacement"}, scale.side_rounds),
            Arm("baseline_edge", "as_is", {"deformer": "edge"}, scale.side_rounds)]
    arms += [Arm(f"label_{round(100 * f)}", "label", {}, scale.side_rounds, f) for f in scale.label_fractions]
    return arms


def _write_parquet(df: pd.DataFrame, path: Path) -> Path:
    with tables.atomic_open(path) as f:
        df.to_parquet(f, index=False)
    return path


def _write_png(png: bytes, path: Path) -> Path:
    with tables.atomic_open(path) as f:
        f.write(png)
    return path


# ----------------------------------------------------------------------------------------------------
# Arms


@task(name="prepare_arm", task_run_name="prepare-arm-{arm_name}", **_NO_CACHE)
def prepare_arm(workspace: str, arm_dir: str, arm_name: str, setup: str, fraction: float, config: dict) -> dict:
    """The arm's workspace: scans/ and truth/ linked to the collection's, tables copied and re-split for the
    arm. Kept as it is when it exists with the same setup (rounds resume in it, with the settings it was
    prepared with, read as the version that wrote them ran: `BlissConfig.recorded`). Returns the arm's config
    (k lowered to |R_PCA| - 1 when the arm starts from fewer registrations)."""
    src = Workspace.open(workspace)
    arm = Path(arm_dir)
    marker = arm / "arm.json"
    old = read_json(marker)
    setup_key = dict(setup=setup, fraction=fraction, source=str(src.root))
    if old is not None:
        if old.get("setup_key") != setup_key:
            raise WorkspaceError(f"{arm} was prepared for another setup ({old.get('setup_key')}); delete the folder "
                                 "to prepare it again")
        return BlissConfig.recorded(old["config"]).to_dict()
    arm.mkdir(parents=True, exist_ok=True)
    for sub in ("scans", "truth"):
        link = arm / sub
        if not link.exists():
            link.symlink_to(getattr(src, f"{sub}_dir").resolve(), target_is_directory=True)
    ws = Workspace.create(arm, template=workspace_template(src))  # the arm registers to the source's template
    scans = tables.read_table(src.table_path("scans"), tables.SCANS)
    regs = tables.read_table(src.table_path("registrations"), tables.REGISTRATIONS)
    regs = regs[regs["source"] == "manual"]  # the arm starts from the manual registrations only
    cfg = BlissConfig.coerce(config, template=workspace_template(src))  # the template's defaults under it
    if setup == "full":
        from bliss_core.synth import load_truth

        extra = sorted(scans.loc[(scans["status"] == "ok") & (scans["split"] == "unregistered"), "scan_id"])
        new_split = {s: ("registered_pca" if i % 2 == 0 else "registered_deform") for i, s in enumerate(extra)}
        rows = []
        for s in extra:
            truth = load_truth(src.truth_dir / f"{s}.npz")
            rows.append(dict(scan_id=s, source="manual", round=0, verts=tables.verts_to_list(truth["canonical_verts"]),
                             pose=truth["pose"].astype(np.float32)))
        scans = scans.assign(split=[new_split.get(s, sp) for s, sp in zip(scans["scan_id"], scans["split"])])
        regs = pd.concat([regs, tables.to_arrow(tables.REGISTRATIONS, rows).to_pandas()], ignore_index=True)
    elif setup == "label":
        keep = set()
        for split in ("registered_pca", "registered_deform"):
            ids = sorted(scans.loc[(scans["status"] == "ok") & (scans["split"] == split), "scan_id"])
            keep |= set(ids[:max(2 if split == "registered_pca" else 1, round(fraction * len(ids)))])
        demote = {s for s, sp in zip(scans["scan_id"], scans["split"]) if sp.startswith("registered") and s not in keep}
        scans = scans.assign(split=["unregistered" if s in demote else sp for s, sp in zip(scans["scan_id"], scans["split"])])
        regs = regs[~regs["scan_id"].isin(demote)]
        n_pca = int(((scans["split"] == "registered_pca") & (scans["status"] == "ok")).sum())
        if cfg.k > n_pca - 1:
            cfg = cfg.replace(k=n_pca - 1, k_max=None if cfg.k_max is None else max(cfg.k_max, n_pca - 1))
    elif setup != "as_is":
        raise ConfigError(f"unknown arm setup {setup!r}")
    tables.write_table(tables.SCANS, scans, ws.table_path("scans"))
    tables.write_table(tables.REGISTRATIONS, regs, ws.table_path("registrations"))
    write_json(marker, dict(arm=arm_name, setup_key=setup_key, config=cfg.to_dict(), status="prepared",
                            prepared_at=utc_now()))
    return cfg.to_dict()


def _arm_complete(arm_dir: Path, digest: str, rounds: int) -> bool:
    """Complete with the same settings, for at least `rounds` rounds (or stopped before them)."""
    info = read_json(arm_dir / "arm.json")
    return bool(info and info.get("status") == "complete" and info.get("config_digest") == digest
                and (info.get("rounds", 0) >= rounds or info.get("stopped_early")))


def run_arm(workspace: str, bench_dir: Path, arm: Arm, base: dict, template: str) -> dict:
    """Prepare and run one arm (skipped when it is complete with the same settings)."""
    log = get_run_logger()
    arm_dir = bench_dir / "arms" / arm.name
    config = dict(base, **arm.overrides)
    cfg = BlissConfig.coerce(prepare_arm(workspace, str(arm_dir), arm.name, arm.setup, arm.fraction, config))
    if _arm_complete(arm_dir, cfg.digest(), arm.rounds):
        log.info(f"benchmark arm {arm.name}: complete, skipped")
        return dict(arm=arm.name, skipped=True)
    t0 = time.perf_counter()
    log.info(f"benchmark arm {arm.name}: {arm.rounds} round(s) in {arm_dir}")
    if arm.setup == "full":  # nothing is pending: one round, run directly (bootstrap stops when U is empty)
        if 1 not in completed_rounds(Workspace.open(arm_dir)):
            round_flow.with_options(flow_run_name=f"{arm.name}-round-1")(str(arm_dir), 1, cfg.to_dict(), template)
    else:
        bootstrap.with_options(flow_run_name=f"{arm.name}-bootstrap")(str(arm_dir), rounds=arm.rounds,
                                                                       config=cfg.to_dict(), template=template)
    n_done = len(completed_rounds(Workspace.open(arm_dir)))
    info = read_json(arm_dir / "arm.json")
    info.update(status="complete", config_digest=cfg.digest(), finished_at=utc_now(), rounds=n_done,
                stopped_early=n_done < arm.rounds, seconds=info.get("seconds", 0.0) + time.perf_counter() - t0)
    write_json(arm_dir / "arm.json", info)
    return dict(arm=arm.name, skipped=False, seconds=time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------------
# Reading the arms


def _finished_arms(bench_dir: Path, arms: list[Arm]) -> list[Arm]:
    return [a for a in arms if (read_json(bench_dir / "arms" / a.name / "arm.json") or {}).get("status") == "complete"]


def _arm_tables(bench_dir: Path, arms: list[Arm]) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(rounds, evaluations, scores) of every finished arm, with an `arm` column."""
    rounds, evals, scores = [], [], []
    for a in arms:
        ws = Workspace.open(bench_dir / "arms" / a.name)
        done = set(completed_rounds(ws))
        r = tables.read_table(ws.table_path("rounds"), tables.ROUNDS)
        e = tables.read_table(ws.table_path("evaluations"), EVALUATIONS)
        s = tables.read_table(ws.table_path("scores"), tables.SCORES)
        njf_seconds = []
        for n in r["round"]:
            hist = (read_json(RoundPaths(ws.rounds_dir, int(n)).njf_info) or {}).get("history") or {}
            njf_seconds.append(hist.get("seconds", math.nan))
        rounds.append(r[r["round"].isin(done)].assign(
            arm=a.name, seconds_njf_train=[x for n, x in zip(r["round"], njf_seconds) if n in done]))
        evals.append(e[e["round"].isin(done)].assign(arm=a.name))
        scores.append(s[s["round"].isin(done)].assign(arm=a.name))
    cat = lambda dfs: pd.concat(dfs, ignore_index=True) if dfs else pd.DataFrame()  # noqa: E731
    return cat(rounds), cat(evals), cat(scores)


def table2_rows(arms: list[Arm], rounds: pd.DataFrame, evals: pd.DataFrame) -> list[dict]:
    """Table 2 analogue: each arm's last round on R_EVAL (X0 for the arm without a deformer, the registration
    otherwise), with set sizes; after the PCA + NJF arm, the paper's PCA only row: X0 of that arm's space."""
    rows = []  # (arm, row name, scored on X0)
    for a in arms:
        rows.append((a, a.name, a.uses_x0))
        if a.name == "pca_njf":
            rows.append((a, "pca_njf_x0", True))  # the paper's PCA only: X0 of BLiSS's own space
    out = []
    for a, row_name, x0 in rows:
        r = rounds[rounds["arm"] == a.name].sort_values("round")
        if r.empty:
            continue
        last = int(r["round"].iloc[-1])
        e = evals[(evals["arm"] == a.name) & (evals["round"] == last)]
        suffix = "_pca_cm" if x0 else "_cm"  # X0, or the registration
        first = evals[(evals["arm"] == a.name) & (evals["round"] == int(r["round"].iloc[0]))]
        mean = lambda df, metric: float(df[metric + suffix].mean()) if len(df) else math.nan  # noqa: E731
        method = ARM_TITLES.get(row_name, f"BLiSS PCA + NJF from {round(100 * a.fraction)} %")
        out.append(dict(arm=row_name, method=method, rounds=last, n_pca_start=int(r["n_pca"].iloc[0]),
                        n_pca_final=int(r["n_pca"].iloc[-1] + r["n_accepted"].iloc[-1]),
                        n_deform=int(r["n_deform"].iloc[0]), n_eval=int(len(e)), n_u=int(r["n_pending"].iloc[0]),
                        v2v_cm=mean(e, "v2v_centred"),
                        v2v_median_cm=float(e["v2v_centred" + suffix].median()) if len(e) else math.nan,
                        v2v_raw_cm=mean(e, "v2v"), posed_v2v_cm=mean(e, "posed_v2v"), v2p_cm=mean(e, "v2p"),
                        v2v_round1_cm=mean(first, "v2v_centred")))
    return out


# ----------------------------------------------------------------------------------------------------
# Per-scan analyses (Figure 3 heat maps, peer, speed)


def _arm_ws(bench_dir: Path, name: str) -> Workspace:
    return Workspace.open(bench_dir / "arms" / name)


@task(name="heat_maps", **_NO_CACHE)
def heat_maps(bench_dir: str, arm_name: str) -> dict:
    """Per-vertex error (cm) of X' for the first eval scan, re-registered with each round's model of the arm."""
    from bliss_core.metrics import per_vertex_error_cm
    from bliss_core.report import render_error_maps, workspace_unit
    from bliss_core.synth import load_truth
    from bliss_core.workspace import load_scan
    from tasks import MODELS

    bench = Path(bench_dir)
    ws = _arm_ws(bench, arm_name)
    done = completed_rounds(ws)
    evals = tables.read_table(ws.table_path("evaluations"), EVALUATIONS)
    scan_id = sorted(evals["scan_id"])[0]
    truth = load_truth(ws.truth_dir / f"{scan_id}.npz")["canonical_verts"].astype(np.float64)
    points = load_scan(ws, scan_id).points
    verts, errors, rows = {}, {}, []
    for n in done:
        model = MODELS.round_model(ws, n)
        set_compute_threads(1)
        with kdtree_threads(1):
            reg = register_points(model, points)
        if n == done[0]:
            verts["round 1, X0 (PCA only)"] = reg.x0
            errors["round 1, X0 (PCA only)"] = per_vertex_error_cm(reg.x0, truth)
        key = f"round {n}, X'"
        verts[key], errors[key] = reg.verts, per_vertex_error_cm(reg.verts, truth)
        rows.append(dict(round=n, scan_id=scan_id, v2v_cm=float(errors[key].mean()),
                         vertex_error_cm=errors[key].astype(np.float32)))
    faces = MODELS.round_model(ws, done[-1]).template.faces
    _write_png(render_error_maps(verts, errors, faces, title=f"{arm_name}: per-vertex error of eval scan {scan_id}",
                                 unit=workspace_unit(ws)),
               bench / "fig3_heatmaps.png")
    _write_parquet(pd.DataFrame(rows), bench / "heatmaps.parquet")
    return dict(scan_id=scan_id, rounds=done)


def _read_peer(path: Path) -> pd.DataFrame:
    """peer.parquet, its column seconds_njf of older versions read as seconds_deform."""
    return pd.read_parquet(path).rename(columns={"seconds_njf": "seconds_deform"})


@task(name="peer_and_speed", **_NO_CACHE)
def peer_and_speed(bench_dir: str, arm_name: str, n_scans: int | None, peer_points: int | None,
                   peer_steps: tuple | None = None) -> str:
    """For the first eval scans: BLiSS (the arm's last round) timed per stage, and trimesh's nricp_amberg from
    BLiSS's projection (the same posed X0); v2v / v2p (cm) of both, canonical and posed. One row per scan in
    peer.parquet (scans already there are skipped)."""
    from bliss_core.metrics import posed_v2v_cm, v2p_cm, v2v_centred_cm, v2v_cm
    from bliss_core.peers import NricpConfig, register_nricp
    from bliss_core.synth import load_truth
    from bliss_core.workspace import load_scan
    from tasks import MODELS

    bench = Path(bench_dir)
    ws = _arm_ws(bench, arm_name)
    last = completed_rounds(ws)[-1]
    model = MODELS.round_model(ws, last)
    faces = model.template.faces
    evals = tables.read_table(ws.table_path("evaluations"), EVALUATIONS)
    ids = sorted(set(evals["scan_id"]))[:n_scans]
    path = bench / "peer.parquet"
    old = _read_peer(path) if path.is_file() else pd.DataFrame(columns=["scan_id"])
    if "bliss_v2v_centred_cm" not in old.columns:  # rows of versions before the centred metric and the posed
        old = pd.DataFrame(columns=["scan_id"])  # frame fix: measured again
    rows = old.to_dict("records")
    log = get_run_logger()
    for scan_id in ids:
        if scan_id in set(old["scan_id"]):
            continue
        truth = load_truth(ws.truth_dir / f"{scan_id}.npz")
        canon, posed_truth = truth["canonical_verts"].astype(np.float64), truth["posed_verts"].astype(np.float64)
        scan = load_scan(ws, scan_id)
        points = scan.points
        set_compute_threads(1)
        with kdtree_threads(1):
            reg = register_points(model, points)
            t = time.perf_counter()
            score_registration(reg.posed, points, threads=1)
            seconds_score = time.perf_counter() - t
            peer = register_nricp(model.template, reg.x0, reg.fit_pose, points, NricpConfig(scan_points=peer_points,
                                                                                 steps=peer_steps))
        row = dict(scan_id=scan_id, round=last, n_points=len(points))
        for who, canonical, posed in (("bliss", reg.verts, reg.posed), ("peer", peer.canonical, peer.posed)):
            row.update({f"{who}_v2v_centred_cm": v2v_centred_cm(canonical, canon),
                        f"{who}_v2v_cm": v2v_cm(canonical, canon), f"{who}_v2p_cm": v2p_cm(canonical, canon, faces),
                        f"{who}_posed_v2v_cm": posed_v2v_cm(posed, scan, posed_truth)})
        rows.append(dict(row, seconds_projection=reg.seconds_fit, seconds_deform=reg.seconds_deform,
                         seconds_final_fit=reg.seconds_final_fit, seconds_score=seconds_score,
                         seconds_bliss=reg.seconds_fit + reg.seconds_deform + reg.seconds_final_fit + seconds_score,
                         seconds_peer=peer.seconds))
        log.info(f"peer on {scan_id}: BLiSS v2v (centred) {row['bliss_v2v_centred_cm']:.2f} cm in "
                 f"{rows[-1]['seconds_bliss']:.1f} s, nricp_amberg {row['peer_v2v_centred_cm']:.2f} cm in "
                 f"{peer.seconds:.1f} s")
        _write_parquet(pd.DataFrame(rows), path)  # after each scan: an interrupted run keeps what is done
    return str(path)


@task(name="generic_spaces_table", **_NO_CACHE)
def generic_spaces_table(bench_dir: str, arm_name: str, n_bodies: int, ks: tuple[int, ...],
                         n_scans: int | None) -> str:
    """Table 3 analogue: generic Anny shape spaces (`generic_space`: with and without local changes, each k of
    `ks`) and the arm's last shape space, each fitted to the first eval scans with the same g + final fit (the
    arm's settings, no deformer), beside the arm's own registrations of those scans. Per-scan rows in
    table3_generic_scans.parquet (kept across runs: rows already there are not redone), the summary in
    table3_generic.parquet."""
    from bliss_core.generic_space import GenericSpaceSpec, default_cache_dir, fit_spaces_to_scans, generic_spaces, \
        summarize_fits
    from bliss_core.round_store import round_config
    from bliss_core.shape_space import load_shape_space
    from tasks import MODELS

    log = get_run_logger()
    bench = Path(bench_dir)
    ws = _arm_ws(bench, arm_name)
    last = completed_rounds(ws)[-1]
    template = MODELS.template(ws, last)
    bliss = load_shape_space(RoundPaths(ws.rounds_dir, last).pca)
    bliss_label = f"BLiSS round {last} space ({bliss.n_train} registrations)"
    spaces, kinds = {bliss_label: bliss}, {bliss_label: "bliss_space"}
    for scale in (0.5, 0.0):
        spec = GenericSpaceSpec(n_bodies=n_bodies, local_change_scale=scale)
        for k, space in generic_spaces(template, spec, ks, default_cache_dir(), log=log.info).items():
            spaces[f"{spec.label}, k = {k}"] = space
            kinds[f"{spec.label}, k = {k}"] = "generic"
    evals = tables.read_table(ws.table_path("evaluations"), EVALUATIONS)
    evals = evals[evals["round"] == last]
    ids = sorted(set(evals["scan_id"]))[:n_scans]
    set_compute_threads(1)
    rows = fit_spaces_to_scans(template, spaces, round_config(ws, last), ws, ids,
                               bench / "table3_generic_scans.parquet", log=log.info)
    table = [dict(r, kind=kinds[r["space"]]) for r in summarize_fits(rows, list(spaces))]
    own = evals[evals["scan_id"].isin(ids)]  # the arm's registrations (PCA + deformer + final fit) of the scans
    table.insert(1, dict(space=f"BLiSS round {last} registration (PCA + NJF + final fit)", kind="bliss_registration",
                         n_train=bliss.n_train, k=bliss.n_components, n_scans=len(own),
                         v2v_cm=float(own["v2v_centred_cm"].mean()),
                         v2v_median_cm=float(own["v2v_centred_cm"].median()),
                         v2v_raw_cm=float(own["v2v_cm"].mean()), v2p_cm=float(own["v2p_cm"].mean()),
                         posed_v2v_cm=float(own["posed_v2v_cm"].mean()),
                         v2v_g_cm=float(own["v2v_centred_pca_cm"].mean()), floor_v2v_cm=math.nan, seconds=math.nan))
    path = _write_parquet(pd.DataFrame(table), bench / "table3_generic.parquet")
    return str(path)


@task(name="diversity_and_modes", **_NO_CACHE)
def diversity_and_modes(bench_dir: str, source: str, arm_name: str, n_pool: int, n_samples: int) -> dict:
    """Table 4 analogue (FPS diversity of BLiSS's first and last shape spaces and of a PCA of all the ground
    truth) and the shape modes picture of the last space."""
    from bliss_core.diversity import diversity_table
    from bliss_core.report import render_shape_modes
    from bliss_core.shape_space import fit_shape_space, load_shape_space
    from bliss_core.synth import load_truth
    from tasks import MODELS

    bench = Path(bench_dir)
    ws = _arm_ws(bench, arm_name)
    done = completed_rounds(ws)
    first = load_shape_space(RoundPaths(ws.rounds_dir, done[0]).pca)
    last = load_shape_space(RoundPaths(ws.rounds_dir, done[-1]).pca)
    src = Workspace.open(source)
    truth = np.stack([load_truth(p)["canonical_verts"] for p in sorted(src.truth_dir.glob("*.npz"))])
    gt = fit_shape_space(truth.astype(np.float64), k=last.n_components)
    spaces = {f"BLiSS round {done[0]} (manual R_PCA, {first.n_train})": first,
              f"BLiSS round {done[-1]} ({last.n_train} registrations)": last,
              f"PCA of all ground truth ({gt.n_train})": gt}
    div = diversity_table(spaces, n_pool=n_pool, n_samples=n_samples)
    rows = [dict(space=a, **{f"to {b}": d for b, d in row.items()}) for a, row in div["distance_cm"].items()]
    _write_parquet(pd.DataFrame(rows), bench / "table4_diversity.parquet")
    faces = MODELS.template(ws, done[-1]).faces
    _write_png(render_shape_modes(last.mean, last.components, last.stddev, faces,
                                  title=f"{arm_name}, round {done[-1]}: mean +- 2 sd along the top 3 components"),
               bench / "fig5_shape_modes.png")
    return dict(rows=rows, n_pool=n_pool, n_samples=n_samples)


# ----------------------------------------------------------------------------------------------------
# The report


def _ratio(a, b) -> float:
    return a / b if b and math.isfinite(a) and math.isfinite(b) else math.nan


def targets(t2: dict, rounds: pd.DataFrame, peer: pd.DataFrame, generic: pd.DataFrame | None = None,
            unit: str = "cm") -> list[dict]:
    """The paper's ratios as targets: met or missed, with the measured value (lengths in `unit`)."""
    out = []

    def add(target, value, met, note=""):
        out.append(dict(target=target, measured=value, met=bool(met) if met is not None else None, note=note))

    full, bliss = t2.get("full_annotation", {}).get("v2v_cm", math.nan), t2.get("pca_njf", {}).get("v2v_cm", math.nan)
    r = _ratio(bliss, full)
    add("BLiSS PCA + NJF within 5 % of FULL ANNOTATION (v2v ratio <= 1.05)", r, r <= 1.05 if math.isfinite(r) else None)
    for name in ("baseline_displacement", "baseline_edge"):
        r = _ratio(t2.get(name, {}).get("v2v_cm", math.nan), bliss)
        add(f"{ARM_TITLES[name]} at least 2x worse than BLiSS (v2v ratio >= 2)", r, r >= 2 if math.isfinite(r) else None)

    def x0_per_round(arm):
        return UNIT_PER_CM[unit] * rounds[rounds["arm"] == arm].sort_values("round")["v2v_centred_pca_cm"].to_numpy()

    po = x0_per_round("pca_njf")  # the paper's PCA only: X0 of BLiSS's space, round by round (its Figure 3)
    improving = len(po) >= 2 and bool(np.all(np.diff(po) < 0))
    loop = x0_per_round("pca_only")
    add(f"PCA only (X0 of the PCA + NJF arm's space) improving round over round (eval v2v per round, {unit})",
        " -> ".join(f"{v:.3f}" for v in po) or "n/a", improving if len(po) >= 2 else None,
        "the arm without a deformer: " + (" -> ".join(f"{v:.3f}" for v in loop) if len(loop) else "not run"))
    if len(peer):
        r = _ratio(float(peer["peer_v2v_centred_cm"].mean()), float(peer["bliss_v2v_centred_cm"].mean()))
        add("BLiSS ahead of trimesh nricp_amberg in v2v (peer / BLiSS > 1)", r, r > 1 if math.isfinite(r) else None)
        r = _ratio(float(peer["seconds_peer"].median()), float(peer["seconds_bliss"].median()))
        add("BLiSS at least 5x faster per scan than the peer (median seconds ratio >= 5)", r,
            r >= 5 if math.isfinite(r) else None, "peer seconds exclude the projection it starts from")
    if generic is not None and len(generic):
        own = generic[generic["kind"] == "bliss_space"].iloc[0]
        same_k = generic[(generic["kind"] == "generic") & (generic["k"] == own["k"])]
        r = _ratio(float(same_k["v2v_cm"].min()), float(own["v2v_cm"])) if len(same_k) else math.nan
        add(f"BLiSS's final space at least as accurate as every generic Anny space of the same k = {int(own['k'])} "
            "(best generic / BLiSS v2v >= 1)", r, r >= 1 if math.isfinite(r) else None,
            "both fitted with g + final fit; the paper's Table 3 claim")
    return out


def write_report(bench_dir: Path, scale_name: str, scale: Scale, arms: list[Arm], source: str,
                 heat: dict | None, diversity: dict | None) -> Path:
    """report.md and the figures and tables that come from the arms' tables. Lengths are printed in the
    collection's template's unit (`workspace_unit`: mm for heads); the Parquet tables keep centimetres."""
    from bliss_core.report import in_unit, markdown_table, render_histograms, render_lines, unit_headers, workspace_unit

    unit = workspace_unit(Workspace.open(source))
    per_cm = UNIT_PER_CM[unit]
    body = unit == "cm"  # the paper's figures are for bodies (CAESAR), in cm
    done = _finished_arms(bench_dir, arms)
    rounds, evals, scores = _arm_tables(bench_dir, done)
    md = [f"# BLiSS benchmark ({scale_name} scale)", ""]
    mach = machine_info(PROJECT_ROOT)
    md += [f"- date: {mach['date']}; commit {mach['commit']}",
           f"- machine: {mach['cpu']}, {mach['cores']} cores, load average {mach['load_average']} at the end; "
           f"Python {mach['python']}, torch {mach['torch']}",
           f"- collection: {source}",
           f"- arms finished: {', '.join(a.name for a in done) or 'none'}"
           + (f"; not finished: {', '.join(a.name for a in arms if a not in done)}" if len(done) < len(arms) else ""),
           f"- settings: {json.dumps(scale.config) if scale.config else 'BlissConfig defaults'}; rounds {scale.rounds} "
           f"(main arms), {scale.side_rounds} (baselines, label efficiency)", ""]
    write_json(bench_dir / "machine.json", mach)
    if rounds.empty:
        md.append("No arm has finished yet.")
        path = bench_dir / "report.md"
        path.write_text("\n".join(md) + "\n")
        return path
    _write_parquet(rounds, bench_dir / "rounds.parquet")
    _write_parquet(evals, bench_dir / "evaluations.parquet")

    # Table 2
    t2 = table2_rows(done, rounds, evals)
    _write_parquet(pd.DataFrame(t2), bench_dir / "table2.parquet")
    full = next((r["v2v_cm"] for r in t2 if r["arm"] == "full_annotation"), math.nan)
    for r in t2:
        r["vs_full"] = _ratio(r["v2v_cm"], full)
    md += [f"## Table 2 analogue: v2v and v2p ({unit}) on R_EVAL", "",
           "Last round of each arm; v2v is the paper's (centred canonical), beside the raw canonical v2v and the "
           "posed v2v in the scan's frame. PCA only (the paper's: X0 of the PCA + NJF arm's space) and the arm "
           "without a deformer are scored on X0, the others on the registration (the deformer's X' after the final "
           "fit). "
           "|R_PCA| at the start and after the last round's acceptances. Arms run different numbers of rounds "
           "(see the scale), so the last column compares every arm after its first round.", "",
           markdown_table(in_unit(t2, unit),
                          ["method", "rounds", "n_pca_start", "n_pca_final", "n_deform", "n_eval", "n_u", "v2v_cm",
                           "v2v_median_cm", "v2v_raw_cm", "posed_v2v_cm", "v2p_cm", "vs_full", "v2v_round1_cm"],
                          ["method", "rounds", "R_PCA start", "R_PCA end", "R_DEFORM", "R_EVAL", "U", "v2v mean",
                           "v2v median", "raw v2v mean", "posed v2v mean", "v2p mean", "v2v / FULL",
                           "v2v mean, round 1"]),
           "", "Paper (CAESAR, 429 registrations): FULL 0.87, BASELINE 1 3.11, BASELINE 2 3.26, PCA only 1.31, "
           "PCA + NJF 0.90 cm." if body else "The paper's face experiment gives no figures to compare with; its body "
           "figures (cm) are for CAESAR bodies.", ""]

    # rounds of every arm
    round_columns = ["arm", "round", "n_pca", "k", "n_pending", "threshold_mm", "n_accepted", "v2v_centred_pca_cm",
                     "v2v_centred_cm", "posed_v2v_cm", "v2v_pca_cm", "v2v_cm", "score_spearman", "seconds_total"]
    md += ["## Rounds of every arm", "",
           markdown_table(in_unit(rounds.sort_values(["arm", "round"]).to_dict("records"), unit), round_columns,
                          unit_headers(round_columns, unit)), ""]

    # Figure 3
    main = next((a.name for a in done if a.name == "pca_njf"), done[0].name)
    panels = {}
    for n in sorted(evals.loc[evals["arm"] == main, "round"].unique()):
        e = evals[(evals["arm"] == main) & (evals["round"] == n)]
        panels[f"round {n}"] = {"PCA only (X0)": (per_cm * e["v2v_centred_pca_cm"]).tolist(),
                                "registration": (per_cm * e["v2v_centred_cm"]).tolist()}
    _write_png(render_histograms(panels, xlabel=f"eval v2v, centred ({unit})", title=f"{main}: eval v2v per round"),
               bench_dir / "fig3_histograms.png")
    md += ["## Figure 3 analogue", "", f"Eval v2v per round ({main}):", "", "![histograms](fig3_histograms.png)", ""]
    if heat:
        md += [f"Per-vertex error of eval scan {heat['scan_id']} over rounds (front above, back below):", "",
               "![heat maps](fig3_heatmaps.png)", ""]

    # Table 3
    generic_path = bench_dir / "table3_generic.parquet"
    generic = pd.read_parquet(generic_path) if generic_path.is_file() else pd.DataFrame()
    if len(generic):
        md += ["## Table 3 analogue: generic shape spaces", "",
               f"Each shape space fitted to {int(generic['n_scans'].max())} eval scans with the same g + final fit "
               "(the arm's settings, no deformer), beside the arm's own registrations of them. Generic spaces: a PCA "
               "of random Anny bodies from Anny's own phenotype distribution (ages 0-90 y, children included; the "
               "collection's bodies are adults 18-65 y), with the collection's local changes or without "
               "(`bliss_core.generic_space`). v2v is the paper's (centred canonical), posed v2v in the scan's "
               f"frame; g: the X0 of the projection alone; floor: the true body projected on the space (means, {unit}; "
               "seconds: median per scan).", "",
               markdown_table(in_unit(generic.to_dict("records"), unit),
                              ["space", "n_train", "k", "n_scans", "v2v_cm", "v2v_median_cm", "v2v_raw_cm", "v2p_cm",
                               "posed_v2v_cm", "v2v_g_cm", "floor_v2v_cm", "seconds"],
                              ["space", "shapes", "k", "scans", "v2v mean", "v2v median", "raw v2v mean", "v2p mean",
                               "posed v2v mean", "g's X0 v2v", "floor v2v", "s / scan"]),
               "", ("Paper (v2v / v2p, cm): SMPL (3,800 registrations, k = 11) 1.72 / 0.62, STAR (15,000) 2.15 / "
                    "0.58, GHUM-PCA (64,000) 6.74 / 3.01, GHUM-VAE 5.89 / 2.63, BLiSS (200) 0.90 / 0.65. " if body
                    else "") + "The synthetic collection is drawn from Anny itself, so a generic Anny space is "
               "closer to its bodies than SMPL's is to CAESAR's.", ""]

    # Table 4 and modes
    if diversity:
        md += ["## Table 4 analogue: diversity", "",
               f"Farthest-point sampling of {diversity['n_samples']} shapes from {diversity['n_pool']} random ones "
               f"(z ~ N(0, I)) of each space; mean distance (RMS vertex distance, {unit}) from each row's samples to "
               "the nearest sample of each column's space (own space: nearest other sample).", "",
               markdown_table([{k: v * per_cm if k.startswith("to ") else v for k, v in r.items()}
                               for r in diversity["rows"]]), "",
               "## Shape modes (Figure 5 analogue)", "", "![shape modes](fig5_shape_modes.png)", ""]

    # peer
    peer_path = bench_dir / "peer.parquet"
    peer = _read_peer(peer_path) if peer_path.is_file() else pd.DataFrame()
    if len(peer):
        summary = [dict({k: peer[f"{who}_{k}"].mean() for k in ("v2v_centred_cm", "v2v_cm", "v2p_cm", "posed_v2v_cm")},
                        method=method, seconds=peer[f"seconds_{who}"].median())
                   for who, method in (("bliss", f"BLiSS PCA + NJF + final fit (round {int(peer['round'].iloc[0])})"),
                                       ("peer", "trimesh nricp_amberg from the same projection"))]
        md += ["## Peer: trimesh nricp_amberg", "",
               f"{len(peer)} eval scans. The peer deforms BLiSS's posed X0 (the same starting alignment) onto "
               f"{scale.peer_points or 'all'} scan points (`use_faces=False`); its canonical result is un-posed with "
               "X0's skinning transforms. Seconds: BLiSS per scan = projection + NJF + final fit + score (median); "
               "peer = nricp_amberg alone (median), on top of the projection it starts from. v2v is the paper's "
               "(centred canonical); posed v2v is in the scan's frame.", "",
               markdown_table(in_unit(summary, unit), ["method", "v2v_centred_cm", "v2v_cm", "v2p_cm", "posed_v2v_cm",
                                                       "seconds"],
                              ["method", f"v2v ({unit})", f"raw canonical v2v ({unit})", f"v2p ({unit})",
                               f"posed v2v ({unit})",
                               "s / scan"]), ""]

    # label efficiency
    label = [a for a in done if a.setup == "label" or a.name == "pca_njf"]
    series, rows = {}, []
    for a in sorted(label, key=lambda a: a.fraction):
        r = rounds[rounds["arm"] == a.name].sort_values("round")
        series[f"{a.name} (start {int(r['n_pca'].iloc[0])} + {int(r['n_deform'].iloc[0])})"] = (
            r["round"].tolist(), (per_cm * r["v2v_centred_cm"]).tolist())
        rows += [dict(arm=a.name, start=f"{int(r['n_pca'].iloc[0])} + {int(r['n_deform'].iloc[0])}", round=int(x.round),
                      n_pca=int(x.n_pca), v2v_centred_cm=x.v2v_centred_cm, v2v_centred_pca_cm=x.v2v_centred_pca_cm)
                 for x in r.itertuples()]
    if rows:
        _write_parquet(pd.DataFrame(rows), bench_dir / "label_efficiency.parquet")
        _write_png(render_lines(series, xlabel="round", ylabel=f"eval v2v (centred), PCA + NJF ({unit})",
                                title="label efficiency: fewer starting registrations"),
                   bench_dir / "label_efficiency.png")
        md += ["## Label efficiency", "",
               "BLiSS PCA + NJF started from fewer manual registrations (the rest join U; k lowered to |R_PCA| - 1 "
               "where needed).", "",
               markdown_table(in_unit(rows, unit), list(rows[0]), unit_headers(list(rows[0]), unit)), "",
               "![label efficiency](label_efficiency.png)", ""]

    # speed
    speed = []
    if len(peer):
        for col, what in (("seconds_projection", "projection g (pose + shape fit)"), ("seconds_deform", "deformer inference"),
                          ("seconds_final_fit", "final fit"), ("seconds_score", "scoring (Chamfer)"),
                          ("seconds_bliss", "per scan total (g + f + final fit + score)")):
            speed.append(dict(stage=what, median_s=float(peer[col].median()), n=len(peer), source="peer.parquet"))
    main_rounds = rounds[rounds["arm"] == main]
    speed.append(dict(stage="PCA rebuild per round", median_s=float(main_rounds["seconds_pca"].median()),
                      n=len(main_rounds), source=f"{main} rounds"))
    speed.append(dict(stage="NJF retrain per round (training only)",
                      median_s=float(main_rounds["seconds_njf_train"].median()), n=len(main_rounds),
                      source=f"{main} njf.json"))
    speed.append(dict(stage="R_DEFORM fits + NJF retrain per round", median_s=float(main_rounds["seconds_deform"].median()),
                      n=len(main_rounds), source=f"{main} rounds"))
    for a in done:
        s = scores[scores["arm"] == a.name]
        if len(s):
            speed.append(dict(stage=f"per pending scan in the round, register + score ({a.name})",
                              median_s=float(s["seconds"].median()), n=len(s), source="scores"))
    _write_parquet(pd.DataFrame(speed), bench_dir / "speed.parquet")
    # scaling: the register stage of every round against the scans it registered (pending + eval)
    scal = rounds.assign(n_scans=rounds["n_pending"] + [int(((evals["arm"] == a) & (evals["round"] == n)).sum())
                                                      for a, n in zip(rounds["arm"], rounds["round"])])
    scal = scal[["arm", "round", "n_scans", "seconds_register"]].sort_values(["arm", "round"])
    _write_parquet(scal, bench_dir / "scaling.parquet")
    fam = scal[scal["arm"].isin([a.name for a in done if a.setup != "full" and not a.name.startswith("baseline")
                                 and not a.uses_x0])]
    slope = math.nan
    if fam["n_scans"].nunique() >= 2:
        slope, intercept = np.polyfit(fam["n_scans"].astype(float), fam["seconds_register"].astype(float), 1)
    _write_png(render_lines({a: (g["n_scans"].tolist(), g["seconds_register"].tolist()) for a, g in scal.groupby("arm")},
                            xlabel="scans registered in the round (pending + eval)", ylabel="seconds, register stage",
                            title="round cost against scans"), bench_dir / "scaling.png")
    md += ["## Speed", "", f"Machine: {mach['cpu']}, {mach['cores']} cores (shared), load average {mach['load_average']}.",
           "", markdown_table(speed, ["stage", "median_s", "n", "source"], ["stage", "median (s)", "n", "from"]), "",
           f"Register stage of a round against the scans it registered ({scal['n_scans'].nunique()} sizes); "
           f"NJF arms' least-squares slope: {slope:.2f} s per scan." if math.isfinite(slope) else
           f"Register stage of a round against the scans it registered ({scal['n_scans'].nunique()} sizes).", "",
           markdown_table(scal.to_dict("records")), "", "![scaling](scaling.png)", ""]
    overhead = data_root() / "benchmarks" / "prefect_overhead.json"
    if overhead.is_file():
        data = json.loads(overhead.read_text())
        quoted = {k: data[k] for k in ("machine", "date", "preset", "task_runner", "task_runs", "server_start_s",
                                       "per_task_run", "shares", "load_average") if k in data}
        if "medians" in data:  # wall-time medians of the plain and the flow runs
            quoted["median_wall_s"] = {k: v.get("wall_s") for k, v in data["medians"].items()}
        md += [f"Prefect's overhead, quoted from {overhead} (the whole file has every run):", "", "```json",
               json.dumps(quoted or data, indent=1)[:3000], "```", ""]
    else:
        md += [f"Prefect's overhead: {overhead} is not there (benchmarks/bm_round.py writes it).", ""]

    # targets
    tg = targets({r["arm"]: r for r in t2}, rounds, peer, generic, unit)
    _write_parquet(pd.DataFrame([dict(t, measured=str(t["measured"])) for t in tg]), bench_dir / "targets.parquet")
    md += ["## The paper's targets", "",
           markdown_table([dict(t, met="n/a" if t["met"] is None else ("met" if t["met"] else "missed")) for t in tg],
                          ["target", "measured", "met", "note"]), ""]
    path = bench_dir / "report.md"
    with tables.atomic_open(path) as f:
        f.write(("\n".join(md) + "\n").encode())
    return path


# ----------------------------------------------------------------------------------------------------
# The flow


@flow(name="benchmark")
def benchmark(workspace: str, scale: str = "small", arms: list[str] | None = None, report_only: bool = False,
              config: dict | None = None, template: str | None = None) -> dict:
    """Run the benchmark arms on the synthetic collection in `workspace` (finished arms are skipped) and write
    WORKSPACE/reports/benchmark/report.md with its figures and tables. arms: a subset of the arm names;
    report_only: no arm, no peer scan and no generic-space fit is run, the report covers the finished arms and
    the peer's and the generic spaces' results so far;
    config: BlissConfig settings over the scale's (e.g. max_workers, task_runner)."""
    if scale not in SCALES:
        raise ConfigError(f"unknown benchmark scale {scale!r}; choose one of {', '.join(SCALES)}")
    sc = SCALES[scale]
    if config:
        sc = replace(sc, config={**sc.config, **config})
    BlissConfig.coerce(sc.config)  # bad settings fail here
    log = get_run_logger()
    ws = Workspace.open(workspace)
    if not any(ws.truth_dir.glob("*.npz")):
        raise WorkspaceError(f"{ws.root} has no ground truth (truth/*.npz): the benchmark needs a synthetic collection; "
                             f"make one with `bliss synth WORKSPACE --preset {PRESET_OF[scale]}`")
    bench = ws.reports_dir / "benchmark"
    bench.mkdir(parents=True, exist_ok=True)
    all_arms = arms_of(sc)
    names = [a.name for a in all_arms]
    unknown = sorted(set(arms or []) - set(names))
    if unknown:
        raise ConfigError(f"unknown benchmark arm(s) {unknown}; known: {names}")
    chosen = [a for a in all_arms if not arms or a.name in arms]
    template = resolve_template(template, workspace)
    t0 = time.perf_counter()
    ran = []
    if not report_only:
        for arm in chosen:
            ran.append(run_arm(str(ws.root), bench, arm, sc.config, template))
    done = {a.name for a in _finished_arms(bench, all_arms)}
    main = "pca_njf" if "pca_njf" in done else None
    heat = div = None
    if main:
        heat = heat_maps(str(bench), main)
        if not report_only:  # the peer takes seconds to a minute per scan: a report-only run uses the rows so far
            peer_and_speed(str(bench), main, sc.peer_scans, sc.peer_points, sc.peer_steps)
            generic_spaces_table(str(bench), main, sc.generic_bodies, sc.generic_ks, sc.generic_scans)
        div = diversity_and_modes(str(bench), str(ws.root), main, sc.diversity_pool, sc.diversity_samples)
    report = write_report(bench, scale, sc, all_arms, str(ws.root), heat, div)
    create_markdown_artifact(markdown=report.read_text()[:60000], key=artifact_key(ws, "benchmark"),
                             description=f"BLiSS benchmark ({scale}) of {ws.root}")
    log.info(f"benchmark ({scale}) of {ws.root}: {len(done)} of {len(all_arms)} arms finished, report {report} "
             f"({time.perf_counter() - t0:.0f} s)")
    return dict(report=str(report), arms_finished=sorted(done), ran=ran, seconds=time.perf_counter() - t0)
