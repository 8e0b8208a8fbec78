"""Task tests call `task.fn(...)` on copies of the tiny workspace: no Prefect server is started.

Prefect is pointed at a temporary PREFECT_HOME before it is imported, so nothing touches ~/.prefect.
"""

import os
import shutil
import tempfile

os.environ["PREFECT_HOME"] = os.environ.setdefault("BLISS_TEST_PREFECT_HOME", tempfile.mkdtemp(prefix="bliss-prefect-"))
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"

import pytest  # noqa: E402

SMALL_NJF = dict(width=16, depth=2, code_width=16, n_scan_points=128, n_shape_points=128, epochs=2)


def copy_workspace(src, dst):
    shutil.copytree(src, dst)
    return dst


@pytest.fixture(scope="session")
def template_file(template):  # `template` builds it on first use
    from bliss_core.config import data_root
    from bliss_core.template_build import template_path

    return str(template_path(data_root()))
