"""Training resumes only from local files of its own run: resume= never fetches a URL, never reads a
checkpoint from elsewhere, and a checkpoint is read without unpickling code (docs/security.md)."""

from __future__ import annotations

import http.server
import threading

import pytest

from contactkit.cli import main as cli

# Refused before the data is read: the dataset need not exist.
BASE = ["train", "fit", "model=contact_dynamics", "data=/nonexistent-dataset", "logger=csv"]


@pytest.fixture
def http_hits():
    """A real HTTP server on 127.0.0.1 that serves a 'checkpoint' and counts the requests it gets."""
    hits: list[str] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - the stdlib's name
            hits.append(self.path)
            body = b"not a checkpoint"
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", hits
    finally:
        server.shutdown()
        server.server_close()


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err  # one line a person can act on, no traceback
    return err


def test_a_url_is_refused_and_never_fetched(http_hits, tmp_path, capsys):
    url, hits = http_hits
    run = tmp_path / "run"
    assert cli([*BASE, f"run_dir={run}", f"resume={url}/evil.ckpt"]) == 2
    assert "never a URL" in _error(capsys)
    assert hits == [] and not run.exists()  # nothing fetched, nothing written


def test_a_checkpoint_outside_the_run_directory_is_refused(tmp_path, capsys):
    elsewhere = tmp_path / "downloads" / "last.ckpt"
    elsewhere.parent.mkdir()
    elsewhere.write_bytes(b"\x80\x04K\x01.")
    run = tmp_path / "run"
    assert cli([*BASE, f"run_dir={run}", f"resume={elsewhere}"]) == 2
    assert "not under run_dir" in _error(capsys)
    # a path that climbs out of the run directory through .. is the same
    (run / "lightning").mkdir(parents=True)
    assert cli([*BASE, f"run_dir={run}", f"resume={run / 'lightning' / '..' / '..' / 'downloads' / 'last.ckpt'}"]) == 2
    assert "not under run_dir" in _error(capsys)


def test_a_symlink_in_the_run_directory_to_a_file_elsewhere_is_refused(tmp_path, capsys):
    elsewhere = tmp_path / "evil.ckpt"
    elsewhere.write_bytes(b"\x80\x04K\x01.")
    run = tmp_path / "run"
    (run / "lightning").mkdir(parents=True)
    (run / "lightning" / "last.ckpt").symlink_to(elsewhere)
    assert cli([*BASE, f"run_dir={run}", "resume=last"]) == 2
    assert "not under run_dir" in _error(capsys)


def test_resume_last_without_a_checkpoint_names_the_file(tmp_path, capsys):
    run = tmp_path / "run"
    assert cli([*BASE, f"run_dir={run}", "resume=last"]) == 2
    err = _error(capsys)
    assert "resume=last" in err and "last.ckpt" in err
