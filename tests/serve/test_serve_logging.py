"""The service's logs: startup lines (address, registry, served models) and one access record per request."""

from __future__ import annotations

import io
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time

import httpx
import pytest

from contactkit.cli import main
from contactkit.serve.registry import Registry
from contactkit.serve.service import access_log, build_server, configure_logging, create_app

ACCESS = "contactkit.serve.access"


@pytest.fixture(scope="module")
def store(tmp_path_factory, exported):
    """A local store with m:1 = exported, m:2 = exported, m@production -> 1."""
    root = tmp_path_factory.mktemp("logging-store")
    reg = Registry(root / "store", cache_dir=root / "cache")
    reg.push(exported, "m")
    reg.push(exported, "m")
    reg.alias("m", 1, "production")
    return root / "store"


def predict_body() -> dict:
    from serve_fixtures import observation

    points, wrench, actions, X = observation(B=1, P=20)
    return {"inputs": {"points": points.tolist(), "wrench_hist": wrench.tolist(), "actions": actions.tolist(),
                       "X_WE0": X.tolist()}}


class Running:
    """The uvicorn server serve() runs (build_server), on a free port in a thread."""

    def __init__(self, app):
        self.server = build_server(app, "127.0.0.1", 0)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> str:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            assert self.thread.is_alive() and time.monotonic() < deadline, "the service did not start"
            time.sleep(0.01)
        return "http://127.0.0.1:%d" % self.server.servers[0].sockets[0].getsockname()[1]

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)


def wait_for(records, n: int, what) -> list[logging.LogRecord]:
    """The access records matching ``what``, once there are ``n`` (a record is written just after its
    response went out, so the client can be a moment ahead of it)."""
    deadline = time.monotonic() + 5
    while True:
        got = [r for r in records if r.name == ACCESS and what(r)]
        if len(got) >= n or time.monotonic() > deadline:
            return got
        time.sleep(0.01)


def test_startup_lines_and_one_access_record_per_request(store, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="contactkit")
    app = create_app(store, cache_dir=tmp_path / "cache")
    with Running(app) as url:
        deadline = time.monotonic() + 5  # logged just after the sockets are bound
        while not any(r.getMessage().startswith("model m:") for r in caplog.records) and time.monotonic() < deadline:
            time.sleep(0.01)
        startup = [r.getMessage() for r in caplog.records if r.name == "contactkit.serve.service"]
        assert any(f"listening on {url}" in m and "no token" in m for m in startup), startup
        assert f"registry: {Registry(store).url}" in startup
        assert "model m: versions 1, 2; aliases @production -> 1" in startup

        resp = httpx.post(f"{url}/v1/models/m@production/predict", json=predict_body())
        assert resp.status_code == 200, resp.text
        assert httpx.get(f"{url}/healthz").status_code == 200
        assert httpx.post(f"{url}/v1/models/nope@production/predict", json=predict_body()).status_code == 404

        (pred,) = wait_for(caplog.records, 1, lambda r: r.path == "/v1/models/m@production/predict")
        (health,) = wait_for(caplog.records, 1, lambda r: r.path == "/healthz")
        (missing,) = wait_for(caplog.records, 1, lambda r: r.path.startswith("/v1/models/nope"))

    assert (pred.levelno, pred.method, pred.status, pred.model, pred.version) == (logging.INFO, "POST", 200,
                                                                                  "m@production", "1")
    assert isinstance(pred.duration_ms, float) and pred.duration_ms >= 0
    assert re.fullmatch(r"127\.0\.0\.1 POST /v1/models/m@production/predict 200 \d+\.\d\d ms "
                        r"model=m@production version=1", pred.getMessage()), pred.getMessage()
    assert (health.method, health.status, health.model) == ("GET", 200, None)
    assert re.fullmatch(r"127\.0\.0\.1 GET /healthz 200 \d+\.\d\d ms", health.getMessage())
    assert (missing.status, missing.model, missing.version) == (404, "nope@production", None)
    assert missing.getMessage().endswith("model=nope@production version=-")


def test_warning_level_silences_the_access_log(store, tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="contactkit")
    app = create_app(store, cache_dir=tmp_path / "cache")
    with Running(app) as url:
        assert httpx.get(f"{url}/healthz").status_code == 200
        caplog.set_level(logging.INFO, logger="contactkit")  # the level is checked per request
        assert httpx.get(f"{url}/v1/registry/models").status_code == 200
        wait_for(caplog.records, 1, lambda r: r.path == "/v1/registry/models")
    got = [(r.method, r.path, r.status) for r in caplog.records if r.name == ACCESS]
    assert got == [("GET", "/v1/registry/models", 200)]  # only the request made at INFO


def test_configure_logging_writes_lines_and_restores_on_close():
    out = io.StringIO()
    before = logging.getLogger("contactkit").level
    setup = configure_logging("warning", stream=out)
    try:
        access_log.info("%s %s", "GET", "/healthz")  # below warning: not written
        shown = {"n": 1}
        logging.getLogger("contactkit.serve.service").warning("odd value %s", shown)
        shown["n"] = 2  # the line shows the value when it was logged, not when it was written
    finally:
        setup.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].endswith("WARNING contactkit.serve.service: odd value {'n': 1}")
    assert logging.getLogger("contactkit").level == before and setup.handler not in logging.getLogger(
        "contactkit").handlers
    with pytest.raises(Exception, match="expected one of debug"):
        configure_logging("verbose")


def test_serve_run_cli_logs_to_stderr(store, tmp_path):
    """The real command in its own process: startup lines name the bound address and the models, and a
    request gets its access line; SIGINT stops it cleanly."""
    proc = subprocess.Popen([sys.executable, "-m", "contactkit", "serve", "run", "--registry", str(store),
                             "--port", "0", "--cache", str(tmp_path / "cache")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    lines: list[str] = []
    try:
        for line in proc.stderr:
            lines.append(line)
            if "model m:" in line:
                break
        text = "".join(lines)
        found = re.search(r"listening on (http://127\.0\.0\.1:\d+)", text)
        assert found, text
        assert "INFO contactkit.serve.service: model m: versions 1, 2; aliases @production -> 1" in text
        url = found.group(1)
        assert httpx.get(f"{url}/healthz").status_code == 200
        line = proc.stderr.readline()
        assert re.search(r"INFO contactkit\.serve\.access: 127\.0\.0\.1 GET /healthz 200 [\d.]+ ms$", line), line
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0


def test_serve_run_help_lists_log_level(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["serve", "run", "--help"])
    assert exc.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "--log-level {debug,info,warning,error}" in help_text
    assert "no access log" in help_text


def test_a_full_queue_drops_records_instead_of_blocking():
    out = io.StringIO()
    setup = configure_logging("info", stream=out, max_queued=0)
    try:
        access_log.info("%s %s", "GET", "/healthz")
        access_log.info("%s %s", "GET", "/healthz")
    finally:
        setup.close()
    assert setup.handler.dropped == 2 and "/healthz" not in out.getvalue()
    assert out.getvalue().rstrip().endswith("WARNING contactkit.serve.service: 2 log records dropped "
                                            "(stderr was not read fast enough)")
