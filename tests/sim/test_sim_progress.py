"""Progress lines of the simulator verbs on stderr, through the real CLI."""

from __future__ import annotations

import io
import re

import pytest

from contactkit.cli import main
from contactkit.sim.progress import EpisodeProgress

LINE = r"\[{label}\] {done}/{total} episodes \(\d+\.\d (s|min)(, ~\d+\.\d (s|min) left)?\)"


def progress_lines(err: str, label: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith(f"[{label}] ")]


def test_sim_spatula_prints_a_line_per_episode(tmp_path, capsys):
    assert main(["sim", "spatula", "--out", str(tmp_path / "raw"), "--episodes", "2", "--steps", "3"]) == 0
    out, err = capsys.readouterr()
    lines = progress_lines(err, "sim spatula")
    assert re.fullmatch(LINE.format(label="sim spatula", done=1, total=2), lines[0]) and "left)" in lines[0]
    assert re.fullmatch(r"\[sim spatula\] 2/2 episodes \(\d+\.\d (s|min)\)", lines[-1]), lines
    assert "[sim spatula]" not in out and "wrote 2 raw spatula episodes" in out  # progress on stderr only
    assert sorted(p.name for p in (tmp_path / "raw").iterdir() if p.is_dir()) == ["spatula_s0_00000",
                                                                                  "spatula_s0_00001"]


def test_sim_gelsight_prints_its_progress(tmp_path, capsys):
    # One episode (a rendered tactile video takes seconds); the per-episode lines are the spatula test's.
    assert main(["sim", "gelsight", "--out", str(tmp_path / "raw"), "--episodes", "1", "--duration", "1.0"]) == 0
    out, err = capsys.readouterr()
    lines = progress_lines(err, "sim gelsight")
    assert len(lines) == 1 and re.fullmatch(r"\[sim gelsight\] 1/1 episodes \(\d+\.\d (s|min)\)", lines[0]), err
    assert "[sim gelsight]" not in out and "wrote 1 raw tactile episodes" in out


def test_sim_press_prints_the_runner_stage_progress(tmp_path, capsys):
    pytest.importorskip("pydrake")
    assert main(["sim", "press", "--out", str(tmp_path / "raw"), "--episodes", "2", "--terrain", "box",
                 "--workers", "0", "+generate.press.terrain_cell=0.004"]) == 0
    out, err = capsys.readouterr()
    assert re.search(r"generate: 2/2 episodes, [\d.]+/s, ETA \d+s, 0 failed", err), err
    assert "wrote 2 presses" in out


def test_episode_progress_throttles_but_always_shows_the_first_and_last():
    quiet, every = io.StringIO(), io.StringIO()
    a = EpisodeProgress("sim x", 5, stream=quiet, min_interval_s=1e9)
    b = EpisodeProgress("sim x", 5, stream=every, min_interval_s=0.0)
    for _ in range(5):
        a.update()
        b.update()
    assert [line.split(" (")[0] for line in quiet.getvalue().splitlines()] == ["[sim x] 1/5 episodes",
                                                                              "[sim x] 5/5 episodes"]
    lines = every.getvalue().splitlines()
    assert [line.split(" (")[0] for line in lines] == [f"[sim x] {i}/5 episodes" for i in range(1, 6)]
    assert all("left)" in line for line in lines[:-1]) and "left" not in lines[-1]
    p = EpisodeProgress("sim x", 4)
    assert p.line(125.0) == "[sim x] 0/4 episodes (2.1 min)"
    p.done = 1
    assert p.line(10.0) == "[sim x] 1/4 episodes (10.0 s, ~30.0 s left)"  # the mean episode times those left
