"""Shared fixtures. Heavy ones (the template, anny, a tiny synthetic collection) are built once per session.

The template is the project's cached data/templates/anny-7k (built on first use, like `bliss template build`);
anny's disk cache goes to data/cache unless ANNY_CACHE_DIR says otherwise.
"""

import os
from pathlib import Path

import pytest

PROJECT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ANNY_CACHE_DIR", str(PROJECT / "data" / "cache" / "anny"))
os.environ.setdefault("WARP_CACHE_PATH", str(PROJECT / "data" / "cache" / "warp"))

from bliss_core.config import data_root  # noqa: E402 - after the cache locations are set

DATA_ROOT = data_root()


@pytest.fixture(scope="session")
def built_template():
    """(template, manifest) of the default anny-7k template."""
    from bliss_core.template_build import ensure_template

    template, manifest, _ = ensure_template(DATA_ROOT, log=lambda *_: None)
    return template, manifest


@pytest.fixture(scope="session")
def template(built_template):
    return built_template[0]


@pytest.fixture(scope="session")
def anny_bodies():
    from bliss_core.anny_body import AnnyBodies

    return AnnyBodies()


@pytest.fixture(scope="session")
def tiny_workspace(tmp_path_factory, template):
    """A tiny synthetic collection (26 scans of ~20k points), generated once per session. Do not modify it:
    copy it (`copy_workspace`) first."""
    from bliss_core.synth import synthesize_collection

    root = tmp_path_factory.mktemp("tiny") / "ws"
    summary = synthesize_collection(root, template, "tiny", seed=7, progress=False, log=lambda *_: None)
    return root, summary


@pytest.fixture(scope="session")
def built_head_template():
    """(template, manifest) of the anny-head template (head and neck)."""
    from bliss_core.template_build import ensure_template

    template, manifest, _ = ensure_template(DATA_ROOT, name="anny-head", log=lambda *_: None)
    return template, manifest


@pytest.fixture(scope="session")
def head_template(built_head_template):
    return built_head_template[0]


@pytest.fixture(scope="session")
def anny_heads():
    from bliss_core.anny_body import AnnyBodies

    return AnnyBodies("head")


@pytest.fixture(scope="session")
def tiny_head_workspace(tmp_path_factory, head_template):
    """A tiny synthetic head collection (26 head scans of ~8k points), generated once per session. Do not
    modify it: copy it first."""
    from bliss_core.synth import synthesize_collection

    root = tmp_path_factory.mktemp("tiny-head") / "ws"
    summary = synthesize_collection(root, head_template, "tiny", seed=7, progress=False, log=lambda *_: None)
    return root, summary
