"""Prefect's overhead on one BLiSS round: the same round's work run as plain Python and through the round flow.

Run:  .venv/bin/python -m benchmarks.bm_round [--preset tiny|small] [--repeats 2] [--workspace SRC]
      [--stock-server] [--task-runs-only]

(a) "plain": bliss_core.round.run_round (the same steps as the flow, the same report files, no Prefect) with a
    thread pool of the flow's worker count as its map;
(b) "flow": the Prefect round flow (flows.round.round_flow, with the task runner the bootstrap gives it).
Round 1 runs on a fresh copy of the workspace each time, interleaved a, b, b, a, a, b ... in one process (neither
way always goes first; the CPU of the process's background threads, Prefect's own, is printed per run), after a
warm-up that imports everything and starts Prefect's temporary server the way `bliss` does (its start is printed
on its own: a process pays it once, not once per round). Printed: wall-time medians per stage and the share
(flow - plain) / flow.

Because the machine is shared, wall times move with other people's load; load-robust views are printed too:
1. CPU accounting: CPU seconds of this process, and of the Prefect server process counted until it has caught
   up with the runs' events (it records them after they finished). Prefect's extra CPU (server included) as a
   share of the flow's: what it costs once every core is busy; and this process's extra CPU alone: what it costs
   when the server runs on a core the round leaves idle (threads mostly hold the GIL: about one core).
2. Per-task-run cost: no-op tasks mapped through a flow with the same task runner, at two fan-out sizes (the
   difference cancels the flow run's fixed cost): wall, CPU here and server CPU per task run, times the round's
   task-run count.
--stock-server keeps all of the temporary server's services (Prefect's default, before
flows._runtime.configure_embedded_server); --task-runs-only measures only 2. (a minute or two).
The result goes to data/benchmarks/prefect_overhead.json (machine, date, commit, medians, shares).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy / torch load their runtimes
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")  # a busy machine starts it slowly

import argparse  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

from benchmarks.common import PROJECT, machine, median  # noqa: E402
from bliss_core.report import machine_info  # noqa: E402

DATA = PROJECT / "data"
OUT = DATA / "benchmarks" / "prefect_overhead.json"
PHASES = ("seconds_pca", "seconds_deform", "seconds_register", "seconds_total")
"""The round's own stage timings (its `rounds` row)."""
SOURCES = {"small": DATA / "demo", "tiny": DATA / "benchmarks" / "workspaces" / "tiny"}
"""Where each preset's collection is read from (seed 0; synthesized there on first use, never modified)."""


def source_workspace(preset: str, path: str | None) -> Path:
    if path:
        src = Path(path)
        if not (src / "tables" / "scans.parquet").is_file():
            raise SystemExit(f"{src} is not a workspace with scans (no tables/scans.parquet); pass a synthesized "
                             "collection (bliss synth DIR --preset small) or leave --workspace out")
        return src
    src = SOURCES[preset]
    if not (src / "tables" / "scans.parquet").is_file():
        from bliss_core.anny_body import default_cache_dirs
        from bliss_core.synth import synthesize_collection
        from bliss_core.template_build import ensure_template

        default_cache_dirs(DATA / "cache")
        template, _, _ = ensure_template(DATA)
        synthesize_collection(src, template, preset, seed=0, progress=False)
    return src


def fresh_copy(src: Path, dst: Path) -> Path:
    """The collection as synthesized, before any round: scans, truth, the scans table and the manual
    registrations (a demo already run in `src` leaves rounds, results and accepted registrations: not copied)."""
    from bliss_core import tables

    shutil.copytree(src, dst, ignore=lambda d, names: [n for n in names if Path(d) == src and n in ("rounds", "reports")
                                                       or Path(d) == src / "tables" and n not in
                                                       ("scans.parquet", "registrations.parquet")])
    (dst / "rounds").mkdir()
    (dst / "reports").mkdir()
    regs = tables.read_table(dst / "tables" / "registrations.parquet", tables.REGISTRATIONS)
    tables.write_table(tables.REGISTRATIONS, regs[regs["source"] == "manual"], dst / "tables" / "registrations.parquet")
    return dst


# ---- CPU seconds: this process (all threads) and the temporary Prefect server ---------------------------------


def server_process():
    """psutil.Process of the temporary Prefect server this process started, or None (an outside server)."""
    import psutil
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    proc = getattr(server, "server_process", None)
    return psutil.Process(proc.pid) if server.running and proc is not None else None


def cpu_seconds() -> tuple[float, float]:
    """(CPU seconds of this process, of the Prefect server process; 0 without one)."""
    server = server_process()
    s = sum(server.cpu_times()[:2]) if server is not None else 0.0
    return time.process_time(), s


def settle(idle_rate: float, limit_s: float = 90.0) -> None:
    """Wait until the server has caught up (it records task runs after they finished): until its CPU over 2 s
    is within 1.5x its idle rate (or `limit_s`)."""
    t_end = time.perf_counter() + limit_s
    while server_process() is not None and time.perf_counter() < t_end:
        s0 = cpu_seconds()[1]
        time.sleep(2.0)
        if cpu_seconds()[1] - s0 <= 1.5 * idle_rate * 2.0 + 0.02:
            return


def thread_cpu() -> dict[int, tuple[str, float]]:
    """{native thread id: (Python thread name, CPU seconds)} of this process's live Python threads (Linux)."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for t in threading.enumerate():
        try:
            fields = Path(f"/proc/self/task/{t.native_id}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, TypeError):
            continue
        out[t.native_id] = (t.name, (int(fields[11]) + int(fields[12])) / tick)
    return out


def background_cpu(before: dict, after: dict) -> dict[str, float]:
    """CPU seconds spent during a run by the threads alive before and after it, but the main thread (the task
    runners' pools come and go with the run; what stays is Prefect's own event loops and workers), by name."""
    used: dict[str, float] = {}
    for tid, (name, cpu) in after.items():
        if tid in before and name != "MainThread":
            key = re.sub(r"[-_ ]?\d+$", "", name)  # worker-1, worker-2 -> worker
            used[key] = used.get(key, 0.0) + cpu - before[tid][1]
    return {k: v for k, v in sorted(used.items(), key=lambda kv: -kv[1]) if v > 0.005}


def measured(run, idle_rate: float = 0.0) -> dict:
    """Wall and CPU seconds of run(); the server's CPU is counted until it has caught up (settle), less its
    idle rate over that wait; and the CPU of this process's background threads (background_cpu)."""
    c0, s0 = cpu_seconds()
    threads0 = thread_cpu()
    t0 = time.perf_counter()
    value = run()
    wall = time.perf_counter() - t0
    c1 = cpu_seconds()[0]
    threads1 = thread_cpu()
    settle(idle_rate)
    waited = time.perf_counter() - t0 - wall
    s1 = cpu_seconds()[1]
    return dict(wall_s=wall, cpu_s=c1 - c0, server_cpu_s=max(0.0, s1 - s0 - idle_rate * waited),
                background_cpu=background_cpu(threads0, threads1), value=value)


def idle_server_rate(seconds: float = 10.0) -> float:
    """CPU seconds per second the server spends with nothing to do (its background services)."""
    s0 = cpu_seconds()[1]
    time.sleep(seconds)
    return (cpu_seconds()[1] - s0) / seconds


# ---- (a) the round as plain Python ------------------------------------------------------------------------------


def plain_round(workspace: str, number: int, cfg, template: str) -> dict:
    """The round without Prefect: bliss_core.round.run_round on a thread pool of cfg.workers threads."""
    from bliss_core.round import run_round

    with ThreadPoolExecutor(max_workers=cfg.workers) as pool:
        return dict(row=run_round(workspace, number, cfg, map_fn=pool.map, template=template))


def task_run_count(workspace: Path, cfg) -> int:
    """Task runs of round 1's flow, from the plan in its round.json: start, PCA, pairs, NJF, register + score +
    prune per pending scan, evaluations, threshold, commit."""
    from bliss_core.round_store import RoundPaths, read_json

    plan = read_json(RoundPaths(workspace / "rounds", 1).info)["plan"]
    return (5 + (plan["n_deform"] if cfg.trains else 0) + 3 * plan["n_pending"]
            + (plan["n_eval"] if cfg.evaluate_rounds else 0))


# ---- (b) the round through Prefect -------------------------------------------------------------------------------


def flow_round(workspace: str, number: int, cfg, template: str) -> dict:
    from flows._runtime import make_task_runner
    from flows.round import round_flow

    run = round_flow.with_options(task_runner=make_task_runner(cfg), flow_run_name=f"round-{number}")
    return dict(row=run(workspace, number, cfg.to_dict(), template))


# ---- per-task-run cost on no-op tasks ------------------------------------------------------------------------------


def per_task_run_cost(workers: int, idle_rate: float, sizes=(40, 240)) -> dict:
    """Seconds (wall, this process's CPU, server CPU) per task run of a no-op task mapped through a flow with a
    thread pool of `workers`, from the difference of two fan-out sizes (cancels the flow run's own cost)."""
    from prefect import flow, task
    from prefect.cache_policies import NO_CACHE
    from prefect.task_runners import ThreadPoolTaskRunner

    @task(name="noop", cache_policy=NO_CACHE, persist_result=False)
    def noop(i: int) -> int:
        return i

    @flow(name="bm-noop", task_runner=ThreadPoolTaskRunner(max_workers=workers))
    def fan_out(n: int) -> int:
        return len([f.result() for f in noop.map(list(range(n)))])

    small, big = (measured(lambda n=n: fan_out(n), idle_rate) for n in sizes)
    n = sizes[1] - sizes[0]
    return {k: (big[k] - small[k]) / n for k in ("wall_s", "cpu_s", "server_cpu_s")}


# ---- main --------------------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=sorted(SOURCES), default="small")
    p.add_argument("--repeats", type=int, default=2, help="runs of each way (interleaved)")
    p.add_argument("--workspace", help="source collection (default: data/demo for small)")
    p.add_argument("--stock-server", action="store_true",
                   help="Prefect's temporary server with all its services (as before configure_embedded_server)")
    p.add_argument("--task-runs-only", action="store_true", help="only the per-task-run cost (no rounds; quick)")
    p.add_argument("--out", default=str(OUT), help=f"result JSON (default {OUT.relative_to(PROJECT)})")
    args = p.parse_args(argv)
    if args.repeats < 1:
        raise SystemExit("--repeats must be at least 1")

    load_start = os.getloadavg()
    print(f"# bm_round  {datetime.now(timezone.utc):%Y-%m-%d %H:%M:%S} UTC\n# {machine()}")
    src = source_workspace(args.preset, args.workspace)
    home = Path(tempfile.mkdtemp(prefix="bm-round-"))
    os.environ.setdefault("PREFECT_HOME", str(home / "prefect"))  # a fresh database, as on a new machine

    from bliss_core.anny_body import default_cache_dirs

    default_cache_dirs(DATA / "cache")
    from prefect import flow

    from bliss_core.config import BlissConfig
    from flows._runtime import configure_embedded_server, prepare_flow_process, resolve_template
    from tasks import MODELS

    embedded = False if args.stock_server else configure_embedded_server()  # what `bliss` does
    cfg = BlissConfig()  # the demo's settings
    template = resolve_template(None)

    @flow(name="bm-warm-up")
    def warm_up() -> None:
        return None

    start = measured(warm_up)
    prepare_flow_process()  # what the bootstrap does once per process
    idle = idle_server_rate()
    server = ("outside server (PREFECT_API_URL)" if server_process() is None else
              "temporary server, " + ("UI-only services off (configure_embedded_server)" if embedded else
                                      "all services (stock)"))
    print(f"workspace {src} ({args.preset}), round 1, {cfg.workers} workers ({cfg.task_runner}), {args.repeats} "
          f"repeats; Prefect: {server}\nserver start + first flow run (once per process): {start['wall_s']:.1f} s; "
          f"idle server CPU {1e3 * idle:.1f} ms/s", flush=True)

    runs = {"plain": [], "flow": []}
    ways = {"plain": plain_round, "flow": flow_round}
    for i in range(0 if args.task_runs_only else args.repeats):
        for way in ("plain", "flow") if i % 2 == 0 else ("flow", "plain"):  # ABBA: neither way always goes first
            ws = home / f"{way}-{i}"
            fresh_copy(src, ws)
            MODELS.clear()  # each run loads its models like a fresh round (run_round has a cache of its own)
            load = os.getloadavg()[0]
            m = measured(lambda: ways[way](str(ws), 1, cfg, template), idle)
            row = m.pop("value")["row"]
            m.update(load=load, n_accepted=row["n_accepted"], n_task_runs=task_run_count(ws, cfg),
                     **{k: row[k] for k in PHASES})
            runs[way].append(m)
            print(f"  {way:5s} #{i + 1}: wall {m['wall_s']:7.1f} s, CPU {m['cpu_s']:7.1f} s + server "
                  f"{m['server_cpu_s']:5.1f} s above idle; " + ", ".join(f"{k[8:]} {m[k]:.1f}" for k in PHASES)
                  + f" s; accepted {m['n_accepted']}, load {load:.2f}", flush=True)
            if m["background_cpu"]:
                print("          CPU of background threads: " + ", ".join(
                    f"{name} {cpu:.2f} s" for name, cpu in m["background_cpu"].items()), flush=True)
            shutil.rmtree(ws, ignore_errors=True)

    cost = per_task_run_cost(cfg.workers, idle)
    print(f"per task run (no-op tasks, same runner; server counted until it caught up): {1e3 * cost['wall_s']:.1f} ms "
          f"wall, {1e3 * cost['cpu_s']:.1f} ms CPU here + {1e3 * cost['server_cpu_s']:.1f} ms server CPU")
    result = dict(benchmark="bm_round", machine=machine(), date=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  commit=machine_info(PROJECT)["commit"], preset=args.preset, workspace=str(src), repeats=args.repeats, workers=cfg.workers,
                  task_runner=cfg.task_runner, server=server, server_start_s=start["wall_s"],
                  idle_server_cpu_per_s=idle, per_task_run=cost, runs=runs)
    if runs["flow"]:
        result.update(summarize(runs, cost, idle))
    load_end = os.getloadavg()
    print(f"load average: start {load_start[0]:.2f}, end {load_end[0]:.2f} (1-min); {load_end[1]:.2f} (5-min)")
    result["load_average"] = dict(start=load_start[0], end=load_end[0], end_5min=load_end[1])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


def summarize(runs: dict, cost: dict, idle: float) -> dict:
    """Medians and shares; printed and returned for the JSON."""
    med = {way: {k: median([r[k] for r in runs[way]]) for k in ("wall_s", "cpu_s", "server_cpu_s", *PHASES)}
           for way in runs}
    flow, plain = med["flow"], med["plain"]
    n_runs = runs["flow"][0]["n_task_runs"]
    server_flow = flow["server_cpu_s"] + idle * flow["wall_s"]  # plain Python has no server at all
    shares = dict(
        wall=(flow["wall_s"] - plain["wall_s"]) / flow["wall_s"],
        # every CPU second Prefect adds, server included: its share of the wall time once the cores are saturated
        cpu=(flow["cpu_s"] + server_flow - plain["cpu_s"]) / (flow["cpu_s"] + server_flow),
        # this process only: the share when the server runs on a core the round leaves idle
        cpu_in_process=(flow["cpu_s"] - plain["cpu_s"]) / flow["cpu_s"],
        task_runs_wall=n_runs * cost["wall_s"] / flow["wall_s"],
        task_runs_cpu=(n_runs * (cost["cpu_s"] + cost["server_cpu_s"]) + idle * flow["wall_s"])
        / (flow["cpu_s"] + server_flow),
    )
    print(f"\nmedians of {len(runs['flow'])}: plain {plain['wall_s']:.1f} s, flow {flow['wall_s']:.1f} s wall")
    for k in PHASES:
        print(f"  stage {k[8:]:9s} plain {plain[k]:7.1f} s   flow {flow[k]:7.1f} s")
    print(f"Prefect's share of the round's wall time, (flow - plain) / flow:  {100 * shares['wall']:6.2f} %")
    print("load-robust views (CPU seconds; other people's load changes them little):")
    print(f"  CPU, server included: plain {plain['cpu_s']:.1f} s, flow {flow['cpu_s']:.1f} s + server "
          f"{server_flow:.1f} s:    {100 * shares['cpu']:6.2f} %")
    print(f"  CPU of this process only (server on a spare core):             {100 * shares['cpu_in_process']:6.2f} %")
    print(f"  {n_runs} task runs x {1e3 * cost['wall_s']:.1f} ms wall / flow wall:                   "
          f"{100 * shares['task_runs_wall']:6.2f} %")
    print(f"  ({n_runs} task runs x {1e3 * (cost['cpu_s'] + cost['server_cpu_s']):.1f} ms + idle server) CPU / flow "
          f"CPU:      {100 * shares['task_runs_cpu']:6.2f} %")
    return dict(medians=med, task_runs=n_runs, share=shares["wall"], shares=shares)


if __name__ == "__main__":
    raise SystemExit(main())
