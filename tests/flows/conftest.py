"""Flow tests: one Prefect test harness (its own server on a temporary SQLite) for the whole session.

PREFECT_HOME points at a temporary folder before Prefect is imported (the harness isolates only the
database; persisted results and settings would otherwise go to ~/.prefect), and the server's telemetry
is off (it logs a locked-database traceback otherwise).
"""

import os
import shutil
import tempfile

os.environ["PREFECT_HOME"] = os.environ.setdefault("BLISS_TEST_PREFECT_HOME", tempfile.mkdtemp(prefix="bliss-prefect-"))
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"

import numpy as np
import pytest  # noqa: E402

TEST_CONFIG = dict(k=8, max_workers=2, acceptance="paper",
                   njf=dict(width=32, depth=2, code_width=32, n_scan_points=256, n_shape_points=256, epochs=5))
"""Small enough for the tiny preset (12 registered_pca scans) and for CI on two cores. The paper's acceptance
rule, so that the tiny preset's 6 pending scans take more than one round (the default rule accepts them all in
round 1: `test_the_default_rule_accepts_all_but_the_outliers_and_the_bootstrap_ends`)."""
TIMING_COLUMNS = ("seconds", "seconds_pca", "seconds_deform", "seconds_register", "seconds_total")


@pytest.fixture(scope="session")
def prefect_harness():
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=300):  # a busy shared machine starts it slowly
        yield


@pytest.fixture(scope="session")
def api_url(prefect_harness):
    """The harness server's API URL, for `bliss` subprocesses (so they do not start a server of their own)."""
    from prefect.settings import PREFECT_API_URL

    return PREFECT_API_URL.value()


@pytest.fixture(scope="session")
def bootstrapped(prefect_harness, tiny_workspace, tmp_path_factory, template):
    """Two BLiSS rounds on a copy of the tiny workspace (uninterrupted), and what the flow returned."""
    from flows import bootstrap

    ws = tmp_path_factory.mktemp("bootstrapped") / "ws"
    shutil.copytree(tiny_workspace[0], ws)
    result = bootstrap(str(ws), rounds=2, config=TEST_CONFIG)
    return ws, result


def copy_workspace(src, dst):
    shutil.copytree(src, dst)
    return dst


def read_tables(ws, names=("scores", "candidates", "registrations", "rounds", "evaluations")):
    """The workspace's tables as DataFrames sorted by their keys, timing columns dropped, list columns as
    tuples (so that DataFrame.equals compares them exactly)."""
    from bliss_core import tables
    out = {}
    for name in names:
        df = tables.read_table(ws / "tables" / f"{name}.parquet", name)
        df = df.drop(columns=[c for c in TIMING_COLUMNS if c in df.columns])
        for col in ("verts", "pose", "betas"):
            if col in df.columns:
                df[col] = [tuple(v.tolist()) for v in df[col]]
        keys = [k for k in ("round", "source", "scan_id") if k in df.columns]
        out[name] = df.sort_values(keys).reset_index(drop=True)
    return out


def assert_same_tables(a: dict, b: dict, rtol: float = 0.0):
    """Tables equal exactly, or with float values (and vertex/pose/beta lists) equal to `rtol`."""
    for name in a:
        assert a[name].columns.tolist() == b[name].columns.tolist(), name
        assert len(a[name]) == len(b[name]), f"{name}: {len(a[name])} vs {len(b[name])} rows"
        if rtol == 0.0:
            assert a[name].equals(b[name]), f"table {name} differs:\n{a[name].compare(b[name])}"
            continue
        for col in a[name].columns:
            x, y = a[name][col], b[name][col]
            if x.dtype.kind == "f" or col in ("verts", "pose", "betas"):
                np.testing.assert_allclose(np.array(x.tolist(), dtype=float), np.array(y.tolist(), dtype=float),
                                           rtol=rtol, atol=1e-9, err_msg=f"{name}.{col}")
            else:
                assert x.equals(y), f"{name}.{col} differs:\n{x.compare(y)}"
