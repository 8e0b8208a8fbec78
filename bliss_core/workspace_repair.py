"""What `bliss check --repair` rebuilds a workspace's tables from: the per-round snapshots of the tables that
cannot be recomputed (rounds/NNN/registrations.parquet and rounds/NNN/scans.parquet, `snapshot_round`, written
when a round commits), the stored scan files, the rounds' candidate files and round.json, and the ground truth.

Each rebuilder (`REBUILD[name]`) returns (rows or None, what was done, what could not be brought back).
`bliss_core.workspace_check` decides which tables need one.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pandas as pd

from . import tables
from .errors import BlissError, ScanError
from .scan_io import DEFAULT_MIN_POINTS, sha256_file
from .workspace import Workspace, read_workspace_scan

SNAPSHOT_TABLES = ("registrations", "scans")

# ---------------------------------------------------------------- snapshots


def snapshot_round(ws: Workspace, number: int) -> list[Path]:
    """Copy the `registrations` and `scans` tables, as they are now, to rounds/NNN/<name>.parquet (validated,
    atomic). The rounds call it when they commit, so that the accepted and manual registrations survive the
    loss of tables/registrations.parquet."""
    out = []
    for name in SNAPSHOT_TABLES:
        df = tables.read_table(ws.table_path(name), name)
        out.append(tables.write_table(name, df, _round_dir(ws, number) / f"{name}.parquet"))
    return out


def _round_dir(ws: Workspace, number: int) -> Path:
    return ws.rounds_dir / f"{int(number):03d}"


def _latest_snapshot(ws: Workspace, name: str, before: int | None = None) -> tuple[int, pd.DataFrame] | None:
    """(round, rows) of the newest readable snapshot of table `name` (of a round < `before` if given)."""
    for number in sorted(_round_numbers(ws), reverse=True):
        if before is not None and number >= before:
            continue
        path = _round_dir(ws, number) / f"{name}.parquet"
        if path.is_file():
            try:
                return number, tables.read_table(path, name)
            except BlissError:
                continue
    return None


def _round_numbers(ws: Workspace) -> list[int]:
    if not ws.rounds_dir.is_dir():
        return []
    return sorted(int(p.name) for p in ws.rounds_dir.iterdir() if p.is_dir() and re.fullmatch(r"\d{3,}", p.name))


def _pca_info(ws: Workspace, number: int) -> dict:
    """rounds/NNN/pca.json of a round ({} when absent or unreadable)."""
    from .round_store import read_json

    try:
        return read_json(_round_dir(ws, number) / "pca.json") or {}
    except BlissError:
        return {}


def complete_rounds(ws: Workspace) -> dict[int, dict]:
    """round number -> round.json of every round marked complete (read from the files, not the tables)."""
    from .round_store import read_json

    out = {}
    for number in _round_numbers(ws):
        try:
            info = read_json(_round_dir(ws, number) / "round.json")
        except BlissError:
            continue
        if info and info.get("status") == "complete":
            out[number] = info
    return out


# ---------------------------------------------------------------- check and repair


def stored_files(ws: Workspace) -> list[tuple[Path, str]]:
    """(file, status) of every stored scan file: scans/ -> ok, quarantine/ -> quarantined (notes and hidden
    files left out)."""
    out = []
    for folder, status in ((ws.scans_dir, "ok"), (ws.quarantine_dir, "quarantined")):
        if folder.is_dir():
            out += [(p, status) for p in sorted(folder.iterdir())
                    if p.is_file() and not p.name.startswith(".") and not p.name.endswith(".reason.txt")]
    return out


def manual_needed(ws: Workspace, scans: pd.DataFrame | None) -> set[str]:
    """Scans of the registered splits: each should have a manual registration."""
    if scans is None:
        return set()
    ok = scans[(scans["status"] == "ok") & scans["split"].str.startswith("registered")]
    return set(ok["scan_id"])


def _truth(ws: Workspace, scan_id: str) -> dict | None:
    path = ws.truth_dir / f"{scan_id}.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None


def candidate_files(ws: Workspace, number: int, info: dict) -> list[tuple[dict, dict]]:
    """(meta, arrays) of round `number`'s candidate files made by its final model, by scan id."""
    from .round_store import load_candidate

    folder = _round_dir(ws, number) / "candidates"
    expect = {"model_version": info["model_version"]} if info.get("model_version") else None
    out = []
    for p in sorted(folder.glob("*.npz")) if folder.is_dir() else []:
        found = load_candidate(p, expect)
        if found is not None:
            out.append(found)
    return out


# ---------------------------------------------------------------- rebuilders: (rows or None, what was done, lost)


def _rebuild_scans(ws, frames, complete):
    snap = _latest_snapshot(ws, "scans")
    known = {}
    if snap is not None:
        known = {r["path"]: r for r in snap[1].to_dict("records")}
    if frames["scans"] is not None:  # readable, with rows whose file is gone: nothing here can bring those back
        gone = [p for p in frames["scans"]["path"] if not (ws.root / p).is_file()]
        return None, "", [f"the file of {len(gone)} scan(s), e.g. {gone[:3]}: restore them from a backup (the rows "
                          "are kept)"]
    rows, guessed, lost = [], [], []
    for p, status in stored_files(ws):
        rel = p.relative_to(ws.root).as_posix()
        sha = sha256_file(p)
        old = known.get(rel)
        if old is not None and old["sha256"] == sha:
            rows.append(old)
            continue
        scan_id = p.name.split(".", 1)[0]
        truth = _truth(ws, scan_id)
        split = str(truth["split"]) if truth is not None and "split" in truth else None
        if split is None:
            guessed.append(scan_id)
        row = dict(scan_id=scan_id, path=rel, sha256=sha, n_points=0, units="", up_axis="", status=status,
                   reason="", split=split or "unregistered", source_name=p.name,
                   ingested_at=datetime.fromtimestamp(p.stat().st_mtime, timezone.utc))
        if status == "ok":
            try:
                scan = read_workspace_scan(ws, p, min_points=DEFAULT_MIN_POINTS, check_subject=False)
                row.update(n_points=scan.n_points, units=scan.units, up_axis=scan.up_axis)
            except ScanError as exc:
                lost.append(f"{rel} is in scans/ but no longer reads ({exc.reason}); it is recorded as quarantined")
                row.update(status="quarantined", reason=exc.reason)
        else:
            note = _reason_note(Path(f"{p}.reason.txt"))
            row.update(reason=note.get("reason", "unreadable"),
                       source_name=Path(note.get("source", p.name)).name)
        rows.append(row)
    if guessed:
        lost.append(f"the split of {len(guessed)} scan(s) (no snapshot or ground truth records it), set to "
                    f"'unregistered': {guessed[:5]}{' ...' if len(guessed) > 5 else ''}")
    source = f"the snapshot of round {snap[0]}" if snap else "re-detection"
    return rows, f"{len(rows)} row(s) rebuilt from scans/ and quarantine/ ({source} for what the files do not say)", lost


def _reason_note(path: Path) -> dict:
    try:
        return dict(line.split(": ", 1) for line in path.read_text().splitlines() if ": " in line)
    except OSError:
        return {}


def _rebuild_scores(ws, frames, complete):
    from .config import BlissConfig
    from .register import score_registration
    from .selection import accept
    from .workspace import load_scan

    keep = frames["scores"]
    have = set(int(r) for r in keep["round"]) if keep is not None else set()
    regs = frames["registrations"]
    rows, lost, rounds_done = [], [], []
    for number, info in sorted(complete.items()):
        if number in have:
            continue
        rounds_done.append(number)
        th = float((info.get("threshold") or {}).get("threshold_mm", math.nan))
        trim = BlissConfig.from_dict(info["config"]).chamfer_trim_fraction
        for meta, arrays in candidate_files(ws, number, info):
            scan_id = meta["scan_id"]
            try:
                chamfer_mm = score_registration(arrays["posed"], load_scan(ws, scan_id).points, trim_fraction=trim)
            except BlissError as exc:
                lost.append(f"round {number}, scan {scan_id}: cannot score it again ({exc})")
                continue
            if regs is not None:
                accepted = bool(((regs["scan_id"] == scan_id) & (regs["source"] == "bliss")
                                 & (regs["round"] == number)).any())
            else:
                accepted = accept(chamfer_mm, th)
            rows.append(dict(round=number, scan_id=scan_id, chamfer_mm=chamfer_mm,
                             fit_chamfer_mm=float(meta.get("fit_chamfer_mm", math.nan)), threshold_mm=th,
                             accepted=accepted, model_version=info.get("model_version", ""),
                             seconds=float(meta.get("seconds", math.nan))))
    df = pd.DataFrame(rows, columns=tables.SCORES.names) if rows else tables.SCORES.empty_table().to_pandas()
    if keep is not None and len(keep):
        df = pd.concat([keep, df], ignore_index=True)
    return df, (f"{len(rows)} score(s) of round(s) {rounds_done} recomputed from their candidate files (a scan "
                "whose registration failed has none: it stays pending and the next round scores it)"), lost


def _rebuild_registrations(ws, frames, complete):
    rows: dict[tuple[str, str], dict] = {}
    done = []
    if frames["registrations"] is not None:
        for r in frames["registrations"].to_dict("records"):
            rows[(r["scan_id"], r["source"])] = r
        done.append(f"{len(rows)} readable row(s) kept")
    snap = _latest_snapshot(ws, "registrations")
    if snap is not None:
        n = 0
        for r in snap[1].to_dict("records"):
            if (r["scan_id"], r["source"]) not in rows:
                rows[(r["scan_id"], r["source"])] = r
                n += 1
        done.append(f"{n} from the snapshot of round {snap[0]}")
    # accepted candidates of the rounds after the snapshot (or of every round without one)
    scores = frames["scores"]
    n_cand = 0
    lost = []
    for number, info in sorted(complete.items()):
        have = sum(1 for (s, src), r in rows.items() if src == "bliss" and int(r["round"]) == number)
        if have >= int(info.get("n_accepted", 0)):
            continue
        if scores is None:
            lost.append(f"round {number}: {int(info['n_accepted']) - have} accepted registration(s) (no snapshot "
                        "and no scores table to tell which)")
            continue
        accepted = set(scores.loc[(scores["round"] == number) & scores["accepted"], "scan_id"])
        for meta, arrays in candidate_files(ws, number, info):
            s = meta["scan_id"]
            if s in accepted and not any(k[0] == s for k in rows):
                rows[(s, "bliss")] = dict(scan_id=s, source="bliss", round=number,
                                          verts=tables.verts_to_list(arrays["verts"]),
                                          pose=np.asarray(arrays["pose"], np.float32))
                n_cand += 1
        have = sum(1 for (s, src), r in rows.items() if src == "bliss" and int(r["round"]) == number)
        if have < int(info.get("n_accepted", 0)):
            lost.append(f"round {number}: {int(info['n_accepted']) - have} accepted registration(s) without a "
                        "candidate file")
    if n_cand:
        done.append(f"{n_cand} accepted candidate(s) of the rounds from rounds/NNN/candidates")
    # manual registrations from their source, the ground truth (synthetic collections)
    n_truth, missing = 0, []
    for scan_id in sorted(manual_needed(ws, frames["scans"])):
        if (scan_id, "manual") in rows:
            continue
        truth = _truth(ws, scan_id)
        if truth is None:
            missing.append(scan_id)
            continue
        rows[(scan_id, "manual")] = dict(scan_id=scan_id, source="manual", round=0,
                                         verts=tables.verts_to_list(truth["canonical_verts"]),
                                         pose=np.asarray(truth["pose"], np.float32))
        n_truth += 1
    if n_truth:
        done.append(f"{n_truth} manual registration(s) from truth/")
    if missing:
        lost.append(f"the manual registration of {len(missing)} scan(s) of the registered splits (no snapshot, no "
                    f"ground truth): {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    ordered = sorted(rows.values(), key=lambda r: (r["source"] != "manual", int(r["round"]), r["scan_id"]))
    return (pd.DataFrame(ordered, columns=tables.REGISTRATIONS.names) if ordered
            else tables.REGISTRATIONS.empty_table().to_pandas()), "; ".join(done) or "nothing to restore", lost


def _rebuild_candidates(ws, frames, complete):
    keep = frames["candidates"]
    have = set(int(r) for r in keep["round"]) if keep is not None else set()
    scores = frames["scores"]
    chamfer = {}
    if scores is not None:
        chamfer = {(int(r), s): c for r, s, c in zip(scores["round"], scores["scan_id"], scores["chamfer_mm"])}
    rows = []
    for number, info in sorted(complete.items()):
        if number in have:
            continue
        for meta, arrays in candidate_files(ws, number, info):
            s = meta["scan_id"]
            rows.append(dict(round=number, scan_id=s, verts=tables.verts_to_list(arrays["verts"]),
                             pose=np.asarray(arrays["pose"], np.float32),
                             betas=np.asarray(arrays["betas"], np.float32),
                             chamfer_mm=float(chamfer.get((number, s), math.nan))))
    df = pd.DataFrame(rows, columns=tables.CANDIDATES.names) if rows else tables.CANDIDATES.empty_table().to_pandas()
    if keep is not None and len(keep):
        df = pd.concat([keep, df], ignore_index=True)
    return df, f"{len(rows)} candidate(s) rebuilt from rounds/NNN/candidates", []


def _rebuild_rounds(ws, frames, complete):
    keep = frames["rounds"]
    have = set(int(r) for r in keep["round"]) if keep is not None else set()
    rows, no_seconds = [], []
    for number, info in sorted(complete.items()):
        if number in have:
            continue
        plan = info.get("plan", {})
        seconds = info.get("seconds") or {}
        if not seconds:
            no_seconds.append(number)
        nan = math.nan
        pca = _pca_info(ws, number)
        rows.append(dict(round=number, n_pca=int(plan.get("n_pca", 0)), k=pca.get("k"),
                         n_deform=int(plan.get("n_deform", 0)),
                         n_pending=int(plan.get("n_pending", 0)),
                         threshold_mm=float((info.get("threshold") or {}).get("threshold_mm", nan)),
                         n_accepted=int(info.get("n_accepted", 0)),
                         **{name: info.get(name) for name in tables.EVAL_SUMMARY + ("score_spearman",
                                                                                    "fit_score_spearman")},
                         **({"v2v_cm": info.get("v2v_deformer_cm", info.get("v2v_njf_cm"))}  # older round.json
                            if info.get("v2v_cm") is None else {}),
                         seconds_pca=float(seconds.get("pca", nan)), seconds_deform=float(seconds.get("deform", nan)),
                         seconds_register=float(seconds.get("register", nan)),
                         seconds_total=float(seconds.get("total", nan))))
    df = pd.DataFrame(rows, columns=tables.ROUNDS.names) if rows else tables.ROUNDS.empty_table().to_pandas()
    if keep is not None and len(keep):
        df = pd.concat([keep, df], ignore_index=True).sort_values("round")
    lost = [f"the seconds of round(s) {no_seconds} (their round.json predates recording them): NaN"] if no_seconds else []
    return df, f"{len(rows)} row(s) rebuilt from rounds/NNN/round.json", lost


def _rebuild_evaluations(ws, frames, complete):
    # recomputing means registering every held-out scan again: left to `bliss evaluate`
    return None, (f"not recomputed here (it registers every held-out scan again): run `bliss evaluate {ws.root}`; "
                  "the rounds table keeps each round's mean v2v"), []


REBUILD = dict(scans=_rebuild_scans, scores=_rebuild_scores, registrations=_rebuild_registrations,
                candidates=_rebuild_candidates, rounds=_rebuild_rounds, evaluations=_rebuild_evaluations)
