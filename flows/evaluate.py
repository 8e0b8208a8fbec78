"""`evaluate`: score a trained round's model on the held-out eval split against its ground truth.

For each eval scan with ground truth: register it, then v2v and v2p (cm) of X0 ("PCA only") and of X'
("PCA + deformer", whichever the round ran) against the true canonical registration. Rows go to the `evaluations` table (reused when the
round already evaluated them with the same model), a summary to reports/evaluation-round-NNN.md.
"""

from __future__ import annotations

import numpy as np
from prefect import flow, unmapped
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.logging import get_run_logger
from prefect.task_runners import ThreadPoolTaskRunner

from bliss_core import tables
from bliss_core.errors import WorkspaceError
from bliss_core.plan import plan_round
from bliss_core.report import UNIT_PER_CM, render_histogram_png, workspace_unit
from bliss_core.workspace import Workspace
from flows._runtime import artifact_key, cpu_count, latest_round, plain, png_data_url
from tasks import evaluate_scan

FIGURES = ("v2v_centred_pca_cm", "v2v_centred_cm", "posed_v2v_pca_cm", "posed_v2v_cm", "v2v_pca_cm", "v2v_cm",
           "v2p_pca_cm", "v2p_cm")
"""Per-scan figures (`tables.EVALUATIONS`), in pairs: PCA only (X0), then the registration."""
ROWS = (("v2v, the paper's (centred canonical)", "v2v_centred"), ("posed v2v, scan frame", "posed_v2v"),
        ("raw canonical v2v", "v2v"), ("v2p", "v2p"))


@flow(name="evaluate", task_runner=ThreadPoolTaskRunner(max_workers=cpu_count()))
def evaluate(workspace: str, round: int | None = None) -> dict:
    """Evaluate round `round` (default: the latest completed one) on the eval split; returns the means and
    medians (cm) of the figures in FIGURES, for PCA only and the registration, and the number of scans."""
    log = get_run_logger()
    ws = Workspace.open(workspace)
    number = latest_round(ws, round)
    truth = {p.stem for p in ws.truth_dir.glob("*.npz")}
    plan = plan_round(tables.read_table(ws.table_path("scans"), tables.SCANS),
                      tables.read_table(ws.table_path("registrations"), tables.REGISTRATIONS), number,
                      truth_ids=truth)
    if not plan.eval:
        raise WorkspaceError(f"{ws.root} has no eval scans with ground truth (split 'eval' and truth/<scan_id>.npz); "
                             "nothing to evaluate")
    log.info(f"evaluating round {number} on {len(plan.eval)} held-out scans")
    rows = [f.result() for f in evaluate_scan.map(unmapped(str(ws.root)), unmapped(number), list(plan.eval))]
    ok = [r for r in rows if r["status"] == "ok"]
    summary = dict(round=number, n_scans=len(ok), n_failed=len(rows) - len(ok))
    for key in FIGURES:
        values = np.array([r[key] for r in ok], dtype=float)
        summary[f"mean_{key}"] = float(values.mean()) if len(values) else None
        summary[f"median_{key}"] = float(np.median(values)) if len(values) else None
    unit = workspace_unit(ws)  # the summary keeps cm; a head's report shows mm
    per_cm = UNIT_PER_CM[unit]
    lines = [f"# Evaluation of round {number} on {len(ok)} held-out scans", "",
             "| figure | PCA only (X0) | registration |", "|---|---|---|"]
    for label, metric in ROWS:
        for stat in ("mean", "median"):
            a, b = summary[f"{stat}_{metric}_pca_cm"], summary[f"{stat}_{metric}_cm"]
            lines.append(f"| {stat} {label} ({unit}) | {per_cm * a:.3f} | {per_cm * b:.3f} |" if a is not None else
                         f"| {stat} {label} ({unit}) | n/a | n/a |")
    png = render_histogram_png({"PCA only": [per_cm * r["v2v_centred_pca_cm"] for r in ok],
                                "registration": [per_cm * r["v2v_centred_cm"] for r in ok]},
                               xlabel=f"v2v, centred ({unit})", title=f"round {number}: held-out v2v error")
    ws.reports_dir.mkdir(exist_ok=True)
    (ws.reports_dir / f"evaluation-round-{number:03d}.png").write_bytes(png)
    md = "\n".join(lines)
    (ws.reports_dir / f"evaluation-round-{number:03d}.md").write_text(
        md + f"\n\n![v2v](evaluation-round-{number:03d}.png)\n")
    create_markdown_artifact(markdown=md + f"\n\n![v2v]({png_data_url(png)})", key=artifact_key(ws, "evaluation"),
                             description=f"evaluation of round {number} of {ws.root}")
    create_table_artifact(table=[plain({k: r[k] for k in ("scan_id", *FIGURES)}) for r in ok],
                          key=artifact_key(ws, "evaluation", "scans"), description="per-scan evaluation")
    if summary["mean_v2v_centred_pca_cm"] is not None:
        log.info(f"round {number}: held-out v2v (centred) {per_cm * summary['mean_v2v_centred_pca_cm']:.2f} {unit} "
                 f"with PCA only, {per_cm * summary['mean_v2v_centred_cm']:.2f} {unit} registered; posed "
                 f"{per_cm * summary['mean_posed_v2v_cm']:.2f} {unit} (means over {len(ok)} scans)")
    return plain(summary)
