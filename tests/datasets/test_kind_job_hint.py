"""``train fit`` on a dataset of the wrong kind names the pipeline job that makes the right one."""

from __future__ import annotations

import pytest

from contactkit.cli import main as cli_main
from contactkit.catalog import job_output_kinds
from helpers_raw import basic_episode


@pytest.fixture(scope="module")
def ft_pose_dataset(tmp_path_factory):
    """The README's first job (ingest) on two tiny episodes: an ft_pose dataset."""
    root = tmp_path_factory.mktemp("ingest")
    for i in range(2):
        basic_episode(root / "raw", f"ep_{i:06d}", n=12)
    assert cli_main(["pipeline", "run", "ingest", f"raw={root / 'raw'}", f"out={root / 'out'}", "workers=0"]) == 0
    return root / "out" / "datasets" / "ft_pose"


def test_the_job_configs_declare_their_output_kinds():
    kinds = job_output_kinds()
    assert kinds["ft_pose"] == ["ingest"]
    assert kinds["contact_dynamics"] == ["contact_dynamics"]
    assert kinds["ndcf"] == ["ndcf"] and kinds["shear"] == ["shear"]
    assert kinds["deformable_rigid"] == ["deformable_rigid"]
    # one job, three kinds (its stages samples@<kind> / pack@<kind>)
    assert kinds["tactile_depth"] == kinds["tactile_grasp"] == kinds["tacgraph"] == ["tacgraph"]
    assert not any("fem_generate" in jobs for jobs in kinds.values())  # it writes raw presses


@pytest.mark.parametrize("family, job", [("contact_dynamics", "contact_dynamics"), ("ndcf", "ndcf"),
                                         ("deformable_rigid", "deformable_rigid")])
def test_kind_mismatch_names_the_job_that_makes_the_kind(ft_pose_dataset, tmp_path, capsys, family, job):
    code = cli_main(["train", "fit", f"model={family}", f"data={ft_pose_dataset}", "trainer=cpu",
                     f"run_dir={tmp_path / 'run'}"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"trains on dataset kind '{family}'" in err and "holds 'ft_pose'" in err
    assert f"contactkit pipeline run {job} raw=RAW out=OUT" in err and f"OUT/datasets/{family}" in err
    assert not (tmp_path / "run").exists()  # refused before the run directory is made
