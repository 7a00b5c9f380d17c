"""Ctrl-C on a pipeline run, as a terminal sends it (SIGINT to the whole process group): the run stops at
once with exit 130 and no worker tracebacks, committed episodes are kept, and a re-run does the rest
without duplicates."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from contactkit.cli import main as cli
from contactkit.pipeline.runner import STATE_DIR


def _committed(out: Path, stage: str) -> list[str]:
    d = out / STATE_DIR / "commits" / stage
    return sorted(p.stem for p in d.glob("*.json")) if d.is_dir() else []


def test_ctrl_c_stops_the_run_and_keeps_committed_work(tmp_path, capsys):
    raw, out = tmp_path / "raw", tmp_path / "out"
    assert cli(["sim", "synth-raw", "--out", str(raw), "--episodes", "4", "--duration", "1"]) == 0
    cmd = [sys.executable, "-m", "contactkit", "pipeline", "run", "ingest", f"raw={raw}", f"out={out}", "workers=2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True,  # its own process group, like a terminal's job
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 300  # a guard against a hang, not a speed target
        while not _committed(out, "ingest") and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before any episode was committed"
        os.killpg(proc.pid, signal.SIGINT)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, output
    assert "interrupted" in output and "Traceback" not in output, output
    kept = _committed(out, "ingest")
    assert 1 <= len(kept) < 4
    capsys.readouterr()
    assert cli(["pipeline", "run", "ingest", f"raw={raw}", f"out={out}", "workers=0"]) == 0
    assert f"ingest: {4 - len(kept)} done, {len(kept)} skipped, 0 failed of 4" in capsys.readouterr().out
    assert len(_committed(out, "ingest")) == 4


def test_a_ctrl_c_during_a_fork_is_held_and_delivered_after_it():
    """A SIGINT that lands while the driver forks a worker would raise inside Python's at-fork hooks, which
    ignore exceptions: the interrupt would be lost. The driver holds SIGINT for the fork; it arrives after."""
    import pytest

    from contactkit.pipeline.runner import _sigint_held

    reached = []
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal (a test worker may ignore it)
    try:
        with pytest.raises(KeyboardInterrupt):
            with _sigint_held():
                os.kill(os.getpid(), signal.SIGINT)
                reached.append("end of the held block")  # not interrupted in here
            reached.append("after")  # interrupted before this line
    finally:
        signal.signal(signal.SIGINT, before)
    assert reached == ["end of the held block"]
