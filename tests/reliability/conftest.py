"""Fixtures shared by the hostile-input files (test_hostile_data.py, test_hostile_cli.py)."""
from __future__ import annotations

from pathlib import Path

import pytest
from reliability_support import tiny_dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return tiny_dataset(tmp_path_factory.getbasetemp())
