"""``sim.fem_common.run_isolated``, the forked child each Drake simulation runs in: results and errors come
back, a crash is one unit's error, and a driver stopped from outside (SIGTERM, SIGKILL: no cleanup runs)
leaves no simulation child running on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from contactkit.errors import ContactkitError, EpisodeError
from contactkit.sim.fem_common import run_isolated


def test_a_result_and_the_units_errors_come_back():
    assert run_isolated(lambda: {"a": [1, 2]}, "u0") == {"a": [1, 2]}

    def episode():
        raise EpisodeError("u1: toppled", retry=False)

    with pytest.raises(EpisodeError, match="u1: toppled") as e:
        run_isolated(episode, "u1")
    assert e.value.retry is False
    with pytest.raises(ContactkitError, match="u2: ZeroDivisionError"):
        run_isolated(lambda: 1 / 0, "u2")


def _abort():
    import faulthandler

    faulthandler.disable()  # no traceback dump in the test's output
    os.abort()


def test_an_abort_in_the_child_is_that_units_error_and_not_retried():
    with pytest.raises(EpisodeError, match=r"u3: Drake simulation crashed \(exit code -6\)") as e:
        run_isolated(_abort, "u3")
    assert e.value.retry is False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (dead, not yet reaped by init) counts as gone
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.is_file() and stat.read_text().split(")")[-1].split()[0] == "Z")


def _wait(cond, what: str, limit_s: float = 60.0) -> None:
    end = time.monotonic() + limit_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(what)
        time.sleep(0.05)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_driver_killed_from_outside_takes_its_simulation_child_with_it(tmp_path, sig):
    pid_file = tmp_path / "child.pid"
    driver = textwrap.dedent(f"""
        import os, time
        from contactkit.sim.fem_common import run_isolated
        def sim():
            open({str(pid_file)!r} + ".tmp", "w").write(str(os.getpid()))
            os.replace({str(pid_file)!r} + ".tmp", {str(pid_file)!r})
            time.sleep(600)  # a long simulation
        run_isolated(sim, "u4")
    """)
    proc = subprocess.Popen([sys.executable, "-c", driver])
    child = None
    try:
        _wait(pid_file.is_file, "the simulation child never started")
        child = int(pid_file.read_text())
        assert _alive(child)
        proc.send_signal(sig)
        proc.wait(60)
        _wait(lambda: not _alive(child), f"the simulation child {child} outlived its driver (signal {sig.name})",
              limit_s=20.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        if child is not None and _alive(child):  # a failed run leaves no sleeper behind
            os.kill(child, signal.SIGKILL)
