"""Fixtures for the serve tests: one exported tiny model per session (export takes ~1 s)."""

from __future__ import annotations

import pytest
from serve_fixtures import make_checkpoint

from contactkit.serve.export import export_model


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    return make_checkpoint(root / "run" / "checkpoint.pt",
                           metrics={"split": "test", "contact_balanced_accuracy": 0.875, "line_error_mm": 3.25})


@pytest.fixture(scope="session")
def exported(checkpoint, tmp_path_factory):
    """An exported model directory (treat as read-only: copy before changing it)."""
    return export_model(checkpoint, tmp_path_factory.mktemp("export") / "model")


@pytest.fixture(scope="session")
def exported_v2(tmp_path_factory):
    """A second, different model (other seed), exported without ONNX."""
    root = tmp_path_factory.mktemp("ckpt2")
    return export_model(make_checkpoint(root / "checkpoint.pt", seed=1), root / "model", onnx=False)
