"""The README's journey from simulation to the robot, run line by line through ``contactkit.cli:main`` in a
fresh directory: the lines are read from README.md, so the test breaks when the README's commands do.

Only sizes change, to keep the suite fast: fewer episodes and steps, and tiny networks for one epoch.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import numpy as np

from contactkit.cli import main
from tests.train.cd_data import TINY

README = Path(__file__).resolve().parents[1] / "README.md"
SMALL = {"--episodes": "4", "--steps": "6"}
TINY_FIT = [*TINY, "eval_after_fit=false"]  # the train tests' tiny networks, one epoch


def journey_lines() -> list[str]:
    block = re.search(r"<!-- journey.*?-->\s*```bash\n(.*?)```\s*<!-- /journey -->", README.read_text(), re.S)
    assert block, "README.md lost its journey block"
    return [ln.split("#")[0].strip() for ln in block.group(1).splitlines() if ln.split("#")[0].strip()]


def test_the_readme_journey_runs_from_simulation_to_a_pulled_model(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CONTACTKIT_CACHE", str(tmp_path / "cache"))
    lines = journey_lines()
    assert [ln.split()[1:3] for ln in lines if ln.startswith("contactkit")] == [
        ["sim", "spatula"], ["pipeline", "run"], ["train", "fit"], ["serve", "export"], ["registry", "push"],
        ["registry", "alias"], ["registry", "pull"]]
    for line in lines:
        if line.startswith("export "):
            key, _, value = line[len("export "):].partition("=")
            monkeypatch.setenv(key, value.replace("$PWD", str(tmp_path)))
            continue
        argv = shlex.split(line)[1:]
        argv = [SMALL.get(argv[i - 1], a) if i else a for i, a in enumerate(argv)]
        if argv[:2] == ["train", "fit"]:
            argv += TINY_FIT
        assert main(argv) == 0, f"{line}\n{capsys.readouterr()}"
    manifest = json.loads((tmp_path / "robot-model" / "MANIFEST.json").read_text())
    assert manifest["name"] == "spatula" and manifest["version"] == 1
    assert (tmp_path / "registry").is_dir()  # the registry the README's export named
    # the pulled model commands the robot: MPPI over it gives a finite action
    from contactkit.models.mppi import MPPIConfig, MPPIController
    from contactkit.serve.demo import _observation
    from contactkit.serve.runtime import load_dir

    model = load_dir(tmp_path / "robot-model")
    points, wrench_hist, goal = _observation(min(model.cfg.n_points, 256), model.cfg.n_wrench_hist)
    action = MPPIController(model, MPPIConfig(n_samples=32, horizon=model.cfg.horizon, seed=0)).command(
        points, wrench_hist, goal)
    assert np.asarray(action).shape == (6,) and np.isfinite(action).all()
