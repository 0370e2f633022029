"""Shared fixtures. Test-only helpers live in the `helpers` package (tests/helpers/): import them as
`from helpers import qa_store` (pytest puts tests/ on sys.path; subprocesses get it on PYTHONPATH).

Fixtures:
  repo_root       Path of the repository (README, docs, manifests).
  demo_list       Path of manifests/demo.txt, the demo building list (synthetic buildings only).
  one_building    a building list file in tmp_path naming "synthetic/t3" (3 views of the framework
                  test stages, helpers.framework_stages), for fast pipeline runs without Blender.
  fake_sources    helpers.framework_stages.FakeSources, restored after the test: tests may change
                  what its buildings are made of (scan_prefix, input_files) to make tasks stale.
"""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def demo_list() -> Path:
    return ROOT / "manifests" / "demo.txt"


@pytest.fixture
def one_building(tmp_path) -> Path:
    p = tmp_path / "b.txt"
    p.write_text("synthetic/t3\n")
    return p


@pytest.fixture
def fake_sources():
    from helpers.framework_stages import FakeSources

    saved = (FakeSources.scan_prefix, dict(FakeSources.input_files))
    yield FakeSources
    FakeSources.scan_prefix, FakeSources.input_files = saved[0], saved[1]
