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
    """Where templates and caches live (`bliss_core.config.data_root`: $BLISS_DATA_DIR, or data/)."""
    from bliss_core.config import data_root as root

    return root()


def _setup_caches() -> None:
    from bliss_core.anny_body import default_cache_dirs

    default_cache_dirs(data_root() / "cache")


def _template(name: str | None = None, force: bool = False):
    """(template, manifest, built_now) of the built-in template `name` (default anny-7k), built if needed."""
    _setup_caches()
    from bliss_core.template import DEFAULT_TEMPLATE
    from bliss_core.template_build import ensure_template

    return ensure_template(data_root(), name=name or DEFAULT_TEMPLATE, force=force)


def _template_name(args, root: Path) -> str:
    """The built-in template a command that makes a workspace uses: --template NAME, else the existing
    workspace's (workspace.json), else anny-7k."""
    from bliss_core.errors import ConfigError
    from bliss_core.template import DEFAULT_TEMPLATE
    from bliss_core.template_profile import template_names
    from bliss_core.workspace import MARKER, Workspace, workspace_template

    if args.template:
        if args.template not in template_names():
            raise ConfigError(f"--template {args.template!r}: a synthetic collection needs a built-in template, one "
                              f"of {', '.join(template_names())}")
        return args.template
    return workspace_template(Workspace(root)) if (Path(root) / MARKER).is_file() else DEFAULT_TEMPLATE


def cmd_template_build(args) -> int:
    t = time.perf_counter()
    template, manifest, built = _template(args.name, force=args.force)
    verb = "built" if built else "up to date (inputs unchanged; --force rebuilds)"
    print(f"template {template.name} {verb}: {template.n_verts} vertices, {len(template.faces)} faces, "
          f"{template.n_joints} joints, joint regressor held-out error {manifest['regressor_heldout_mean_mm']:.3f} mm "
          f"mean ({time.perf_counter() - t:.1f} s)")
    return 0


def cmd_template_export(args) -> int:
    import numpy as np
    import trimesh

    from bliss_core.template import template_arrays

    template, _, _ = _template(args.name)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mesh_path = out / f"{template.name}.ply"
    trimesh.Trimesh(template.verts, template.faces, process=False).export(mesh_path)
    arrays_path = out / f"{template.name}.npz"
    np.savez_compressed(arrays_path, **template_arrays(template))
    print(f"wrote {mesh_path} (canonical mesh, template vertex order) and {arrays_path} (verts, faces, weights, "
          f"bone_names, parents, a_pose, joint_regressor_* and from_anny_* as CSR arrays: "
          f"from_anny maps Anny's {template.from_anny.shape[1]:,} vertices to the template)")
    return 0


def cmd_init(args) -> int:
    from bliss_core.workspace import Workspace

    ws = Workspace.create(args.workspace, template=args.template)
    from bliss_core.workspace import workspace_template

    print(f"workspace ready at {ws.root}, template {workspace_template(ws)} (drop scans into {ws.inbox_dir} or run `bliss ingest`)")
    return 0


def cmd_synth(args) -> int:
    from bliss_core.synth import synthesize_collection

    template, _, _ = _template(_template_name(args, Path(args.workspace)))
    summary = synthesize_collection(Path(args.workspace), template, args.preset, args.seed,
                                    progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    return 0


def cmd_ingest(args) -> int:
    from bliss_core.ingest import ingest_files
    from bliss_core.workspace import Workspace, inbox_files

    ws = Workspace.open(args.workspace)
    files = args.files or inbox_files(ws)
    records = ingest_files(ws, files, split=args.split, units=args.units, up_axis=args.up_axis,
                           move=not args.copy)
    for r in records:
        reason = f"[{r['reason']}] " if r["reason"] else ""
        print(f"{r['status']:12s} {r['scan_id'] or '-':24s} {reason}{r['message']}")
    # 3 when a file was quarantined or not taken in (unreadable, missing, a link out of its folder); a copy of a
    # scan already there (skipped as a duplicate with --copy) is not a failure
    failed = [r for r in records if r["status"] == "quarantined"
              or (r["status"] == "skipped" and r["reason"] != "duplicate")]
    return 3 if failed else 0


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


def cmd_check(args) -> int:
    from bliss_core.workspace_check import check_workspace

    report = check_workspace(args.workspace, repair=args.repair)
    print("\n".join(report.lines()))
    return 0 if report.healthy else 3


# ---------------------------------------------------------------- rounds (Prefect flows)


def _prefect_env() -> None:
    """Before Prefect is imported: no telemetry from the temporary local server (it logs a locked-database
    traceback otherwise); a start timeout that a busy machine can meet (the default 20 s is not always enough);
    without PREFECT_API_URL, the temporary server's UI-only services off (flows._runtime.configure_embedded_server);
    the anny caches where the template build expects them."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    from flows._runtime import configure_embedded_server

    configure_embedded_server()
    _setup_caches()


def _load_config(args, template: str | None = None):
    """BlissConfig from --config (JSON or YAML) and the flags that override it, on top of the defaults of the
    template `template` (a name: the workspace's, `template_profile`); ConfigError when invalid."""
    from bliss_core.errors import ConfigError
    from bliss_core.config import BlissConfig

    data = {}
    if getattr(args, "config", None):
        path = Path(args.config)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read the config file {path}: {exc}") from None
        try:
            if path.suffix.lower() in (".yaml", ".yml"):
                import yaml

                data = yaml.safe_load(text) or {}
            else:
                data = json.loads(text)
        except Exception as exc:  # noqa: BLE001 - any parse error is the user's file
            raise ConfigError(f"config file {path} is not valid {'YAML' if path.suffix.lower() in ('.yaml', '.yml') else 'JSON'}: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path} must hold a mapping of settings")
    flags = dict(k=args.k, k_max=args.k_max, bliss_weight=args.bliss_weight, max_workers=args.workers,
                 threshold_ceiling_mm=args.ceiling_mm, acceptance=args.acceptance, rounds=args.rounds)
    data.update({k: v for k, v in flags.items() if v is not None})
    if getattr(args, "deformer", None):
        data["deformer"] = args.deformer
    if args.pca_only:
        data["deformer"] = "none"
    if args.njf_epochs is not None:
        data["njf"] = dict(data.get("njf") or {}, epochs=args.njf_epochs)
    if args.dask is not None:
        data["task_runner"] = "dask"
        data["dask_address"] = args.dask or None
    return BlissConfig.coerce(data, template=template)


def _workspace_config(args):
    """`_load_config` for the workspace `args.workspace` (its template's defaults under the settings)."""
    from bliss_core.workspace import Workspace, workspace_template

    return _load_config(args, workspace_template(Workspace.open(args.workspace)))


def cmd_bootstrap(args) -> int:
    return cmd_bootstrap_config(args, _workspace_config(args))  # invalid settings stop here, before Prefect starts


def cmd_bootstrap_config(args, cfg) -> int:
    from bliss_core.locks import round_lock
    from bliss_core.workspace import Workspace

    ws = Workspace.open(args.workspace)
    with round_lock(ws):  # a second round-running process is refused here, before Prefect starts
        _prefect_env()
        from flows import bootstrap

        t = time.perf_counter()
        result = bootstrap(str(ws.root), rounds=cfg.rounds, config=cfg.to_dict(), template=args.template)
    _print_rounds(ws)
    print(f"\n{result['stopped']} ({time.perf_counter() - t:.0f} s). Tables: {ws.tables_dir}; models: "
          f"{ws.rounds_dir}; reports: {ws.reports_dir}")
    return 0


def _print_rounds(ws) -> None:
    import pandas as pd

    from bliss_core import tables
    from bliss_core.report import in_unit, unit_headers, workspace_unit

    rows = tables.read_table(ws.table_path("rounds"), tables.ROUNDS).sort_values("round")
    if rows.empty:
        print("no round yet (run `bliss bootstrap WORKSPACE`)")
        return
    cols = ["round", "n_pca", "k", "n_pending", "threshold_mm", "n_accepted", "v2v_centred_pca_cm", "v2v_centred_cm",
            "posed_v2v_cm", "v2v_pca_cm", "v2v_cm", "score_spearman", "seconds_total"]
    unit = workspace_unit(ws)  # a head's errors are a few mm
    shown = pd.DataFrame(in_unit(rows[cols].to_dict("records"), unit), columns=cols)
    shown.columns = unit_headers(cols, unit)
    print(shown.to_string(index=False, float_format=lambda v: f"{v:.2f}"))


def cmd_register(args) -> int:
    from bliss_core.errors import ConfigError
    from bliss_core.workspace import Workspace

    ws = Workspace.open(args.workspace)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; give a folder for the meshes and registrations.parquet "
                          "(it is created when missing)")
    _prefect_env()
    from flows import register_scans
    from flows._runtime import latest_round
    from tasks import MODELS

    MODELS.round_model(ws, latest_round(ws, args.round))  # a missing or damaged model fails here, before the flow

    result = register_scans(str(ws.root), [str(s) for s in args.scans], str(args.out), round=args.round,
                            units=args.units, up_axis=args.up_axis)
    n = result["n_ok"] + result["n_fit_failed"] + result["n_failed"]
    print(f"registered {result['n_ok']} of {n} scan(s) with round {result['round']}"
          + (f"; the fit of {result['n_fit_failed']} failed (status fit_failed: meshes written, not to be used)"
             if result["n_fit_failed"] else "")
          + (f"; {result['n_failed']} could not be registered (see their reason)" if result["n_failed"] else "")
          + f": meshes in {args.out}, table {result['table']}")
    return 0 if result["n_ok"] == n else 3


def cmd_evaluate(args) -> int:
    from bliss_core.workspace import Workspace

    ws = Workspace.open(args.workspace)
    _prefect_env()
    from flows import evaluate

    s = evaluate(str(ws.root), round=args.round)
    report = ws.reports_dir / f"evaluation-round-{s['round']:03d}.md"
    print(f"round {s['round']} on {s['n_scans']} held-out scans, means (cm), PCA only / registration: v2v (the "
          f"paper's, centred) {s['mean_v2v_centred_pca_cm']:.3f} / {s['mean_v2v_centred_cm']:.3f}; posed v2v "
          f"{s['mean_posed_v2v_pca_cm']:.3f} / {s['mean_posed_v2v_cm']:.3f}; raw canonical v2v "
          f"{s['mean_v2v_pca_cm']:.3f} / {s['mean_v2v_cm']:.3f}; v2p {s['mean_v2p_pca_cm']:.3f} / "
          f"{s['mean_v2p_cm']:.3f} (report: {report})")
    return 0


def cmd_demo(args) -> int:
    from bliss_core.synth import synthesize_collection
    from bliss_core.template import DEFAULT_TEMPLATE

    name = _template_name(args, Path(args.workspace)) if args.workspace else (args.template or DEFAULT_TEMPLATE)
    root = Path(args.workspace) if args.workspace else data_root() / ("demo" if name == DEFAULT_TEMPLATE else f"demo-{name}")
    name = _template_name(args, root)
    cfg = _load_config(args, name)
    template, _, _ = _template(name)
    print(f"1/2 synthetic collection ({args.preset} preset, template {template.name}) in {root}")
    synthesize_collection(root, template, args.preset, args.seed, progress=not args.quiet)
    print(f"2/2 BLiSS bootstrap, {cfg.rounds} rounds (progress below; with PREFECT_API_URL set, also in the Prefect UI)")
    args.workspace = str(root)
    cmd_bootstrap_config(args, cfg)
    from bliss_core.workspace import Workspace

    ws = Workspace.open(root)
    reports = sorted(ws.reports_dir.glob("round-*.md"))
    print(f"\nresults: tables in {ws.tables_dir} (scores, candidates, registrations, rounds, evaluations); "
          f"models in {ws.rounds_dir}; reports: {', '.join(str(r) for r in reports) or ws.reports_dir}")
    print(f"register new scans with: bliss register {ws.root} SCAN... --out DIR")
    return 0


def cmd_status(args) -> int:
    from bliss_core import tables
    from bliss_core.plan import plan_round
    from bliss_core.workspace import Workspace

    ws = Workspace.open(args.workspace)
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS)
    regs = tables.read_table(ws.table_path("registrations"), tables.REGISTRATIONS)
    rounds = tables.read_table(ws.table_path("rounds"), tables.ROUNDS)
    nxt = int(rounds["round"].max()) + 1 if len(rounds) else 1
    plan = plan_round(scans, regs, nxt)
    print(f"workspace {ws.root}: {int((scans.status == 'ok').sum())} scans ok, "
          f"{int((scans.status != 'ok').sum())} quarantined; registrations: "
          f"{int((regs.source == 'manual').sum())} manual, {int((regs.source == 'bliss').sum())} accepted by BLiSS; "
          f"{len(plan.pending)} scans pending")
    _print_rounds(ws)
    return 0


# ---------------------------------------------------------------- operations: inbox ingest, serve, server


def cmd_inbox(args) -> int:
    """The ingest flow once on the workspace's inbox (a triggered round runs inline)."""
    cfg = _workspace_config(args)
    from bliss_core.workspace import Workspace

    ws = Workspace.open(args.workspace)
    _prefect_env()
    from flows.ingest import ingest_inbox

    r = ingest_inbox(str(ws.root), settle_seconds=args.settle, round_at=args.round_at, config=cfg.to_dict(),
                     template=args.template)
    print(f"{len(r['ingested'])} scan(s) ingested, {len(r['quarantined'])} quarantined, {len(r['waiting'])} still "
          f"being written; {len(r['registered'])} registered with the latest round; {r['n_pending']} pending "
          f"({r['n_new']} new)" + ("; a round was run" if r["round_started"] else ""))
    for source, reason in r["quarantined"]:
        print(f"quarantined: {source} ({reason})")
    return 0


def cmd_serve(args) -> int:
    cfg = _workspace_config(args)
    from bliss_core.workspace import Workspace

    ws = Workspace.open(args.workspace)
    _prefect_env()
    from flows.serve import deployment_name, serve_workspace

    name = args.name or deployment_name(ws.root)
    cron = None if args.round_cron in ("", "none") else args.round_cron
    print(f"serving ingest/{name} every {args.interval:g} s and next-round/{name} "
          f"{'on cron ' + repr(cron) if cron else 'when the ingest triggers it'} for {ws.root}; "
          f"drop scans into {ws.inbox_dir}. Ctrl-C or SIGTERM stops.", flush=True)
    serve_workspace(str(ws.root), name=name, interval_s=args.interval, cron=cron, settle_seconds=args.settle,
                    round_at=args.round_at, config=cfg.to_dict(), template=args.template)
    print("stopped serving; schedules paused", flush=True)
    return 0


def server_env(host: str = "127.0.0.1", port: int = 4200, database_url: str | None = None,
               auth: str | None = None, ui_api_url: str | None = None) -> dict[str, str]:
    """The environment of `prefect server start` for `bliss server`: the API host and port, the URL the UI's
    browser calls (`ui_api_url`, default http://<host>:<port>/api), the database (SQLite in PREFECT_HOME
    unless `database_url`, e.g. postgresql+asyncpg://user:pass@db:5432/prefect) and basic auth ("user:pass",
    required when `host` is not a loopback address). No telemetry, no promotional content in the UI."""
    import ipaddress

    from bliss_core.errors import ConfigError

    if not 0 < int(port) < 65536:
        raise ConfigError(f"port must be 1..65535, got {port}")
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False  # a host name: reachable from elsewhere
    if auth is not None and (":" not in auth or auth.startswith(":") or auth.endswith(":")):
        raise ConfigError("the auth string must be USER:PASSWORD (e.g. --auth admin:a-long-secret)")
    if not loopback and not auth:
        raise ConfigError(f"the server would listen on {host}, beyond this machine, without authentication: "
                          "pass --auth-file FILE (USER:PASSWORD on its first line) or set "
                          "PREFECT_SERVER_API_AUTH_STRING; clients then set "
                          "PREFECT_API_AUTH_STRING to the same string")
    env = {"PREFECT_SERVER_API_HOST": host, "PREFECT_SERVER_API_PORT": str(int(port)),
           "PREFECT_UI_API_URL": ui_api_url or f"http://{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{int(port)}/api",
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT": "false"}
    if auth:
        env["PREFECT_SERVER_API_AUTH_STRING"] = auth
    if database_url:
        if not database_url.startswith(("postgresql+asyncpg://", "sqlite+aiosqlite://")):
            raise ConfigError(f"database URL {mask_password(database_url)!r} is not supported: use "
                              "postgresql+asyncpg://USER:PASSWORD@HOST:5432/DB (PostgreSQL through asyncpg)")
        env["PREFECT_API_DATABASE_CONNECTION_URL"] = database_url
    return env


def mask_password(url: str) -> str:
    """The URL with its password replaced by ***, for printing."""
    import re

    return re.sub(r"(//[^:/@]+:)[^@]*@", r"\1***@", url)


def server_auth(args) -> str | None:
    """The server's auth string: --auth-file (its first line), else $PREFECT_SERVER_API_AUTH_STRING, else --auth
    (which every user of the machine sees in `ps` while the command starts: warned against)."""
    from bliss_core.errors import ConfigError

    if args.auth_file:
        try:
            lines = Path(args.auth_file).read_text().splitlines()
        except OSError as exc:
            raise ConfigError(f"cannot read the auth file {args.auth_file}: {exc.strerror or exc}; it must hold "
                              "USER:PASSWORD on its first line") from None
        auth = lines[0].strip() if lines else ""
        if not auth:
            raise ConfigError(f"the auth file {args.auth_file} is empty; write USER:PASSWORD on its first line")
        return auth
    if args.auth:
        print("bliss server: warning: --auth puts the password in the process list (ps) and the shell history; "
              "use --auth-file FILE or the environment variable PREFECT_SERVER_API_AUTH_STRING", file=sys.stderr)
        return args.auth
    return os.environ.get("PREFECT_SERVER_API_AUTH_STRING") or None


def cmd_server(args) -> int:
    env = server_env(args.host, args.port, args.database_url or os.environ.get("PREFECT_API_DATABASE_CONNECTION_URL"),
                     server_auth(args), args.ui_api_url)
    db = mask_password(env.get("PREFECT_API_DATABASE_CONNECTION_URL", "")) or "SQLite in $PREFECT_HOME"
    print(f"Prefect server on http://{args.host}:{args.port} (UI and API; the UI calls {env['PREFECT_UI_API_URL']}), "
          f"database {db}, basic auth {'on' if 'PREFECT_SERVER_API_AUTH_STRING' in env else 'off (loopback only)'}. "
          f"Clients: PREFECT_API_URL=http://{args.host}:{args.port}/api", flush=True)
    # `prefect server start` in flows/_server.py (its API docs behind the auth too); the auth string travels in
    # the environment, not on the command line. The server replaces this process: signals reach it.
    argv = [sys.executable, "-m", "flows._server", "--host", args.host, "--port", str(args.port)]
    path = os.pathsep.join(p for p in (str(PROJECT_ROOT), os.environ.get("PYTHONPATH")) if p)
    os.execve(argv[0], argv, {**os.environ, **env, "PYTHONPATH": path})
    return 0  # pragma: no cover


def cmd_benchmark(args) -> int:
    from bliss_core.errors import ConfigError

    from bliss_core.template import DEFAULT_TEMPLATE

    name = args.template if not args.workspace and args.template and args.template != DEFAULT_TEMPLATE else None
    root = Path(args.workspace) if args.workspace else data_root() / "-".join(
        ["benchmark"] + ([name] if name else []) + [args.scale])
    if args.scale == "paper" and not args.report_only and not args.yes_paper:
        raise ConfigError("the paper scale runs for many hours (1,229 scans, 7 arms); pass --yes-paper to start it")
    from bliss_core.synth import synthesis_interrupted, synthesize_collection

    if not (root / "workspace.json").is_file() or synthesis_interrupted(root):  # a new or unfinished collection
        template, _, _ = _template(_template_name(args, root))
        print(f"synthetic collection ({args.scale} preset, seed {args.seed}, template {template.name}) in {root}")
        synthesize_collection(root, template, args.scale, args.seed, progress=not args.quiet)
    config = {}
    if args.workers is not None:
        config["max_workers"] = args.workers
    if args.task_runner:
        config["task_runner"] = args.task_runner
    arms = [a for a in (args.arms or "").split(",") if a] or None
    _prefect_env()
    from flows.benchmark import benchmark

    result = benchmark(str(root), scale=args.scale, arms=arms, report_only=args.report_only, config=config or None,
                       template=args.template)
    print(f"{len(result['arms_finished'])} arm(s) finished: {', '.join(result['arms_finished'])}; "
          f"report: {result['report']}")
    return 0


# ---------------------------------------------------------------- the parser: one function per command

_DESCRIPTION = ("BLiSS: register raw 3D body scans to a template and grow a body shape space from a few manual "
                "registrations. Data (templates, caches) lives in $BLISS_DATA_DIR (default: the project's data/ "
                "folder); each scan collection lives in a workspace folder.")
SCAN_TYPES = "PLY, OBJ, STL, OFF, XYZ, PTS, NPZ"


def _config_flags(q) -> None:
    """The flags of the commands that run rounds: a settings file and the settings most often changed."""
    q.add_argument("--config", help="settings file (JSON or YAML) of a BlissConfig: k, fit, njf, deformer, "
                                    "threshold_ceiling_mm, max_workers, ...; flags below override it")
    q.add_argument("--k", type=int, help="PCA components (default 11)")
    q.add_argument("--k-max", type=int, help="let the space grow with R_PCA: min(K_MAX, max(k, |R_PCA| // 2)) "
                   "components per round (default: k fixed, as the paper)")
    q.add_argument("--bliss-weight", type=float, help="weight in the PCA of a registration BLiSS accepted, relative "
                   "to a manual one, (0, 1] (default 1, the paper's plain PCA)")
    q.add_argument("--workers", type=int, help="scans registered in parallel (default: one per core)")
    q.add_argument("--acceptance", choices=["outliers", "paper"],
                   help="how a round's threshold is set: 'outliers' (default: every registration but the outliers "
                        "of the round's scores) or 'paper' (the paper's best score + spread)")
    q.add_argument("--ceiling-mm", type=float, help="absolute cap of the acceptance threshold, mm (default 20)")
    q.add_argument("--njf-epochs", type=int, help="training epochs of the deformation model per round")
    q.add_argument("--deformer", choices=["none", "njf", "displacement", "edge"],
                   help="deformation model f: none (PCA only), njf (default), or a non-rigid baseline")
    q.add_argument("--pca-only", action="store_true", help="no deformation model (X' = X0): --deformer none")
    q.add_argument("--dask", nargs="?", const="", metavar="ADDRESS",
                   help="run the per-scan tasks on Dask: a LocalCluster, or the scheduler at ADDRESS")
    q.add_argument("--template", help="a built-in template (anny-7k, anny-head) or a template .npz; default: the "
                                      "workspace's (workspace.json), which it must match")


def _ingest_flags(q) -> None:
    """The flags of the commands that run the ingest flow (inbox, serve): the inbox's and a round's."""
    q.add_argument("--settle", type=float, default=10.0, metavar="SECONDS",
                   help="a file counts as complete once unmodified this long (default 10); files named "
                        "*.part, *.tmp, *.partial, *.crdownload or .* are always left alone")
    q.add_argument("--round-at", type=int, default=10, metavar="N",
                   help="start a round once N new scans are pending (default 10; 0: never)")
    _config_flags(q)


def _command(sub, name: str, func, help: str, description: str | None = None, *, workspace: bool = True,
             **defaults) -> argparse.ArgumentParser:
    """The parser of command `name`: its one-line `help` (in `bliss --help`), its `description` (default: the
    help), a WORKSPACE argument unless `workspace` is false, and `func` (plus `defaults`) as what it runs."""
    q = sub.add_parser(name, help=help, description=description or help)
    if workspace:
        q.add_argument("workspace")
    q.set_defaults(func=func, **defaults)
    return q


def _template_name_flag(q, help: str) -> None:
    from bliss_core.template_profile import PROFILES

    q.add_argument("--name", "--template", dest="name", choices=list(PROFILES), default=None,
                   help=help + "; " + "; ".join(f"{p.name}: {p.description}" for p in PROFILES.values()))


def _add_template(sub) -> None:
    t = sub.add_parser("template", help="build or export a built-in template (anny-7k: the body, the default; "
                                        "anny-head: head and neck)",
                       description="build or export a built-in template (anny-7k: the body, the default; anny-head: "
                                   "head and neck)")
    tsub = t.add_subparsers(dest="template_command", required=True, metavar="ACTION")
    b = tsub.add_parser("build", help="build a template from Anny (cached in data/templates/NAME; rebuilt only "
                                      "when its inputs change)")
    _template_name_flag(b, "which template (default anny-7k)")
    b.add_argument("--force", action="store_true", help="rebuild even if the cached template is current")
    b.set_defaults(func=cmd_template_build)
    e = tsub.add_parser("export", help="write the template mesh (PLY, vertex order kept) and its arrays, "
                                       "including the from_anny map, for outside tools",
                        description="Write OUT/NAME.ply (canonical mesh, template vertex order) and OUT/NAME.npz "
                                    "(verts, faces, weights, skeleton, start pose, joint regressor, and from_anny: the "
                                    "sparse V x A map that puts any Anny mesh of that topology (A = 13,718 body "
                                    "vertices, 4,538 head vertices) into template topology).")
    e.add_argument("out", help="output folder")
    _template_name_flag(e, "which template (default anny-7k)")
    e.set_defaults(func=cmd_template_export)


def _workspace_template_flag(q) -> None:
    from bliss_core.template_profile import PROFILES

    q.add_argument("--template", choices=list(PROFILES), default=None,
                   help="the built-in template of a new workspace (default: an existing workspace's, else anny-7k); "
                        "an existing workspace keeps its own")


def _add_init(sub) -> None:
    q = _command(sub, "init", cmd_init, "create an empty workspace folder")
    _workspace_template_flag(q)


def _add_synth(sub) -> None:
    s = _command(sub, "synth", cmd_synth, "generate a synthetic scan collection with ground truth",
                 "Generate a synthetic scan collection with ground truth into a workspace (deterministic for a "
                 "seed; resumes where it stopped).")
    s.add_argument("--preset", choices=["tiny", "small", "paper"], default="small",
                   help="tiny: 26 scans of 20k points (tests); small: 20/20/30/100 (demo); "
                        "paper: 100/100/229/800 (the paper's protocol)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    _workspace_template_flag(s)


def _add_ingest(sub) -> None:
    g = _command(sub, "ingest", cmd_ingest, "validate scan files and bring them into a workspace",
                 "Validate scan files and bring them into a workspace; bad files are quarantined with their "
                 "reason, never deleted.")
    g.add_argument("files", nargs="*", help=f"scan files ({SCAN_TYPES}); default: the inbox")
    g.add_argument("--split", default="unregistered")
    g.add_argument("--units", choices=["m", "mm"], help="override unit detection")
    g.add_argument("--up-axis", choices=["y", "z"], help="override up-axis detection")
    g.add_argument("--copy", action="store_true", help="copy instead of moving the files")


def _add_scans(sub) -> None:
    _command(sub, "scans", cmd_scans, "summarize a workspace's scans table")


def _add_check(sub) -> None:
    ck = _command(sub, "check", cmd_check, "check a workspace's tables against its files; --repair rebuilds what "
                                           "the files allow and reports what it could not",
                  "Read every table of the workspace and compare it with the files (scans/, quarantine/, "
                  "rounds/NNN/). With --repair, a damaged table file is kept aside (tables/NAME.parquet.damaged-TIME) "
                  "and the table rebuilt: scans from the stored files, scores and candidates from "
                  "rounds/NNN/candidates, rounds from rounds/NNN/round.json, registrations (which cannot be "
                  "recomputed) from the latest round's snapshot rounds/NNN/registrations.parquet and the ground "
                  "truth. Exit status 3 when something needs a repair or could not be brought back.")
    ck.add_argument("--repair", action="store_true", help="rebuild what the files allow")


def _add_bootstrap(sub, name: str = "bootstrap") -> None:
    r = _command(sub, name, cmd_bootstrap,
                 "run BLiSS rounds on a workspace (resumable)" if name == "bootstrap" else "same as bootstrap",
                 "Run BLiSS rounds (PCA rebuild, deformer retrain, register, score, threshold, accept) until the "
                 "workspace has --rounds rounds, nothing is pending, or a round accepts nothing. Completed rounds are "
                 "kept; an interrupted round is finished, reusing what it computed. Results: WORKSPACE/tables "
                 "(scores, candidates, registrations, rounds, evaluations), WORKSPACE/rounds/NNN (models), "
                 "WORKSPACE/reports; progress and artifacts in the Prefect UI when PREFECT_API_URL points at a "
                 "server.")
    r.add_argument("--rounds", type=int, help="total rounds the workspace should have (default 3)")
    _config_flags(r)


def _add_run(sub) -> None:
    _add_bootstrap(sub, "run")


def _add_register(sub) -> None:
    rg = _command(sub, "register", cmd_register, "register scan files with a trained round's model",
                  f"Register scan files ({SCAN_TYPES}; metres or millimetres) with the latest (or --round) "
                  "completed round's model. Writes DIR/<stem>.canonical.ply and DIR/<stem>.posed.ply (template "
                  "topology and vertex order; the posed one overlays the scan in its own frame, in metres) and "
                  "DIR/registrations.parquet (betas, pose, Chamfer, status and reason per scan). Exit status 3 when "
                  "some scan could not be registered.")
    rg.add_argument("scans", nargs="+", help="scan files")
    rg.add_argument("--out", required=True, help="output folder DIR")
    rg.add_argument("--round", type=int, help="round whose model to use (default: the latest completed)")
    rg.add_argument("--units", choices=["m", "mm"], help="override unit detection")
    rg.add_argument("--up-axis", choices=["y", "z"], help="override up-axis detection")


def _add_evaluate(sub) -> None:
    ev = _command(sub, "evaluate", cmd_evaluate, "v2v / v2p of a round's model on the eval split",
                  "v2v / v2p (cm) of PCA only and PCA + deformer on the held-out eval split.")
    ev.add_argument("--round", type=int, help="round to evaluate (default: the latest completed)")


def _add_demo(sub) -> None:
    dm = _command(sub, "demo", cmd_demo, "synthesize the demo collection and bootstrap it",
                  "The whole pipeline on a synthetic collection: build the template if needed, synthesize a "
                  "collection (resumable), run BLiSS rounds with the embedded Prefect default (no server to start), "
                  "and print the rounds table and where the tables, models and reports are. Rerunning resumes where "
                  "it stopped.", workspace=False)
    dm.add_argument("--workspace", help="where (default: DATA_ROOT/demo; DATA_ROOT/demo-anny-head with --template "
                                        "anny-head)")
    dm.add_argument("--preset", choices=["tiny", "small", "paper"], default="small")
    dm.add_argument("--seed", type=int, default=0)
    dm.add_argument("--rounds", type=int, help="total rounds (default 3)")
    dm.add_argument("--quiet", action="store_true", help="no progress bar while synthesizing")
    _config_flags(dm)


def _add_status(sub) -> None:
    _command(sub, "status", cmd_status, "rounds, counts and latest figures of a workspace")


def _add_benchmark(sub) -> None:
    bm = _command(sub, "benchmark", cmd_benchmark, "the paper's protocol on a synthetic collection",
                  "Run the benchmark arms (BLiSS PCA + NJF, PCA only, FULL ANNOTATION, the two non-rigid baselines, "
                  "label efficiency), each in its own workspace under WORKSPACE/reports/benchmark/arms (resumable; "
                  "finished arms are skipped), then write report.md with PNG figures and Parquet tables beside it. "
                  "Without --workspace, DATA_ROOT/benchmark-SCALE (synthesized with the scale's preset when "
                  "missing). See docs/BENCHMARKS.md.", workspace=False)
    bm.add_argument("--scale", choices=["tiny", "small", "paper"], default="small",
                    help="tiny: tests (minutes); small: the demo preset (about an hour on 2 cores); paper: the "
                         "paper's protocol (hours)")
    bm.add_argument("--workspace", help="a synthetic collection (with truth/); default DATA_ROOT/benchmark-SCALE")
    bm.add_argument("--seed", type=int, default=0, help="seed when the collection is synthesized")
    bm.add_argument("--arms", help="comma-separated subset of arms to run (default: all)")
    bm.add_argument("--report-only", action="store_true",
                    help="run no arm and no peer scan; report on the finished arms and the peer scans so far")
    bm.add_argument("--workers", type=int, help="scans registered in parallel (default: one per core)")
    bm.add_argument("--task-runner", choices=["threads", "processes"], help="per-scan task runner (default threads)")
    bm.add_argument("--template", help="a built-in template (anny-7k, anny-head) or a template .npz; default: the "
                                       "workspace's (a new collection: anny-7k)")
    bm.add_argument("--yes-paper", action="store_true", help="confirm a paper-scale run (hours)")
    bm.add_argument("--quiet", action="store_true", help="no progress bar while synthesizing")


def _add_inbox(sub) -> None:
    ib = _command(sub, "inbox", cmd_inbox, "run the ingest flow once on the workspace's inbox",
                  "The ingest flow once (what `bliss serve` runs on a schedule): every complete inbox file is "
                  "validated and moved into scans/ or quarantine/, recorded in the scans table, registered with the "
                  "latest round's model, and a round runs when at least --round-at new scans are pending.",
                  rounds=None)
    _ingest_flags(ib)


def _add_serve(sub) -> None:
    sv = _command(sub, "serve", cmd_serve, "serve the ingest and next-round deployments",
                  "Serve two Prefect deployments until SIGTERM / Ctrl-C: ingest/NAME (the inbox ingest every "
                  "--interval seconds, one run at a time) and next-round/NAME (one more round on --round-cron, or "
                  "when the ingest triggers it). Needs a Prefect server: `bliss server`, then "
                  "PREFECT_API_URL=http://127.0.0.1:4200/api.", rounds=None)
    sv.add_argument("--name", help="deployment name (default: the workspace folder's name)")
    sv.add_argument("--interval", type=float, default=60.0, metavar="SECONDS", help="ingest interval (default 60)")
    sv.add_argument("--round-cron", default="0 2 * * *", metavar="CRON",
                    help="cron of the round deployment (default '0 2 * * *'; 'none': no schedule)")
    _ingest_flags(sv)


def _add_server(sub) -> None:
    se = _command(sub, "server", cmd_server, "start a local Prefect server with the UI",
                  "Run `prefect server start` with the settings this pipeline needs: the UI on http://HOST:PORT, "
                  "SQLite in $PREFECT_HOME or PostgreSQL with --database-url, basic auth with --auth (required when "
                  "HOST is not a loopback address), no telemetry.", workspace=False)
    se.add_argument("--host", default="127.0.0.1", help="listen address (default 127.0.0.1; 0.0.0.0 needs --auth)")
    se.add_argument("--port", type=int, default=4200)
    se.add_argument("--database-url", help="postgresql+asyncpg://USER:PASSWORD@HOST:5432/DB (default: "
                                           "$PREFECT_API_DATABASE_CONNECTION_URL, else SQLite)")
    se.add_argument("--auth-file", metavar="FILE", help="basic auth: a file whose first line is USER:PASSWORD "
                                                         "(the way to pass it; or $PREFECT_SERVER_API_AUTH_STRING)")
    se.add_argument("--auth", metavar="USER:PASSWORD", help="basic auth string on the command line: visible to every "
                                                            "user in `ps`, prefer --auth-file")
    se.add_argument("--ui-api-url", help="API URL as the browser reaches it (default http://HOST:PORT/api)")


class _OneLineCommands(argparse.HelpFormatter):
    """`bliss --help` with each command and its help on one line (argparse measures the command names without
    the indent it prints them with, so the longest would go on a line of their own)."""

    def add_argument(self, action):
        super().add_argument(action)
        if isinstance(action, argparse._SubParsersAction):
            self._action_max_length += 2 * self._indent_increment


COMMANDS = (_add_template, _add_init, _add_synth, _add_ingest, _add_scans, _add_check, _add_bootstrap, _add_run,
            _add_register, _add_evaluate, _add_demo, _add_status, _add_benchmark, _add_inbox, _add_serve, _add_server)
"""One function per command, in the order `bliss --help` lists them."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bliss", description=_DESCRIPTION, formatter_class=_OneLineCommands)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return p


def parse_args(parser: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """parse_args, except that the file lists of `ingest` and `register` may come after options
    (`bliss ingest WS --copy FILE...`): argparse leaves such files unrecognized, they are appended here."""
    args, extra = parser.parse_known_args(argv)
    files = {"ingest": "files", "register": "scans"}.get(getattr(args, "command", None))
    if extra and files and not any(e.startswith("-") for e in extra):
        setattr(args, files, [*(getattr(args, files) or []), *extra])
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def main(argv=None) -> int:
    args = parse_args(build_parser(), argv)
    from bliss_core.errors import BlissError

    try:
        return args.func(args)
    except BlissError as exc:
        print(f"bliss: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if "flows._runtime" in sys.modules:  # a command that ran flows: let the temporary server record the
            from flows._runtime import let_embedded_server_record  # last task runs before it stops

            let_embedded_server_record()


if __name__ == "__main__":
    sys.exit(main())
