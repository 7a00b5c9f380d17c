from __future__ import annotations

from pathlib import Path

import pytest
from cd_data import make_dataset


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> Path:
    """One tiny contact_dynamics dataset for every train test (read-only: copy it to change it)."""
    return make_dataset(tmp_path_factory.mktemp("cd"))
