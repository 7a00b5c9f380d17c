"""Shared fixtures. Tests make their own data; nothing is downloaded."""

from __future__ import annotations

import os

import pytest

# Keep BLAS/torch from oversubscribing the 2 cores when workers run in parallel.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")


def pytest_collection_modifyitems(config, items):
    try:
        import torch

        has_gpu = torch.cuda.is_available()
    except ImportError:  # pragma: no cover
        has_gpu = False
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if item.get_closest_marker("gpu") is not None and not has_gpu:
            item.add_marker(skip_gpu)


@pytest.fixture(autouse=True)
def _faulthandler_survives_each_test():
    """A test that runs a Lightning Trainer of its own would leave SIGSEGV at SIG_DFL (see
    contactkit.train.fit.keep_fatal_signal_handlers): a later crash of the run would print no traceback."""
    from contactkit.train.fit import keep_fatal_signal_handlers

    with keep_fatal_signal_handlers():
        yield
