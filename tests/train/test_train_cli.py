"""``contactkit train …`` as a Hydra and Lightning user runs it, through the real entry point: presets that
exist, --cfg, -m sweeps, run directories that never overwrite each other, resume=last / ckpt_path=,
metrics kept across resumes, hyperparameters logged, one-line errors, and progress in a log file."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
import torch
from cd_data import TINY

from contactkit.cli import main as cli
from contactkit.train.fit import wandb_mode


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_an_unknown_experiment_is_an_error_naming_the_presets(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli(["train", "fit", "experiment=cd_tiny", "data=/nowhere"]) == 2
    err = _err(capsys)
    assert "experiment=cd_tiny: no such preset" in err and "cd_cpu" in err and "ndcf_cpu" in err
    assert not (tmp_path / "runs").exists()
    assert cli(["train", "presets"]) == 0
    out = capsys.readouterr().out
    assert "experiment:" in out and "cd_demo" in out and "trainer:" in out and "cpu" in out
    assert "@package" not in out  # Hydra's package directive is not a preset's description


def test_override_errors_keep_hydras_message_and_are_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli(["train", "fit", "data=/nowhere", "trainer.max_epoch=5"]) == 2
    err = _err(capsys)
    assert "Could not override 'trainer.max_epoch'" in err and "+trainer.max_epoch=5" in err
    assert "did you mean trainer.max_epochs?" in err
    assert cli(["train", "fit", "data=/nowhere", "trainer.max_epochs=abc"]) == 2
    assert "trainer.max_epochs=abc: expected a number" in _err(capsys)
    assert cli(["train", "fit", "data=/nowhere", "--cfg", "nope"]) == 2
    assert "expected job | hydra | all" in _err(capsys)


@pytest.mark.skipif(torch.cuda.is_available(), reason="about a machine without a GPU")
def test_a_gpu_trainer_on_a_cpu_machine_is_one_line(dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli(["train", "fit", f"data={dataset}", "trainer=gpu", *TINY]) == 2
    err = _err(capsys)
    assert "trainer=gpu needs a CUDA GPU" in err and "trainer=cpu" in err


def test_cfg_prints_the_resolved_config_and_trains_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli(["train", "fit", "--cfg", "job", "data=/nowhere", "experiment=cd_cpu", "optim.lr=3e-4"]) == 0
    out = capsys.readouterr().out
    assert "lr: 0.0003" in out and "data: /nowhere" in out and "hydra:" not in out
    assert cli(["train", "fit", "data=/nowhere", "--cfg", "hydra"]) == 0
    assert "hydra:" in capsys.readouterr().out
    assert not (tmp_path / "runs").exists()


def test_multirun_gives_one_run_directory_per_job_and_a_summary(dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli(["train", "fit", "-m", f"data={dataset}", "optim.lr=1e-3,1e-4", "eval_after_fit=false", *TINY]) == 0
    sweeps = list((tmp_path / "runs" / "contact_dynamics" / "full" / "multirun").iterdir())
    assert len(sweeps) == 1
    summary = json.loads((sweeps[0] / "sweep.json").read_text())
    assert [j["overrides"][1] for j in summary["jobs"]] == ["optim.lr=0.001", "optim.lr=0.0001"]
    assert [j["status"] for j in summary["jobs"]] == ["done", "done"]
    lrs = [torch.load(Path(j["checkpoint"]), weights_only=True)["config"]["optim"]["lr"] for j in summary["jobs"]]
    assert lrs == [1e-3, 1e-4]
    assert "sweep: 2 done, 0 failed" in capsys.readouterr().out


def _rows(run: Path) -> list[dict]:
    with open(run / "csv" / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_runs_never_overwrite_each_other_and_resume_keeps_the_metrics(dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    common = [f"data={dataset}", "eval_after_fit=false", *[x for x in TINY if "max_epochs" not in x]]
    assert cli(["train", "fit", *common, "trainer.max_epochs=1"]) == 0
    assert cli(["train", "fit", *common, "trainer.max_epochs=1", "optim.lr=1e-4"]) == 0
    base = tmp_path / "runs" / "contact_dynamics" / "full"
    runs = sorted(p for p in base.iterdir() if p.is_dir() and not p.is_symlink())
    assert len(runs) == 2 and all((r / "checkpoint.pt").is_file() for r in runs)
    assert (base / "latest").resolve() == runs[1]
    assert "lr: 0.0001" in (runs[1] / "csv" / "hparams.yaml").read_text()  # the config as hyperparameters
    before = _rows(runs[1])
    assert {r["epoch"] for r in before} == {"0"}
    capsys.readouterr()
    # resume=last continues the latest run of the preset, in place; ckpt_path= is its alias
    assert cli(["train", "fit", *common, "trainer.max_epochs=2", "optim.lr=1e-4", "resume=last"]) == 0
    assert "resuming" in capsys.readouterr().out
    after = _rows(runs[1])
    assert {r["epoch"] for r in after} == {"0", "1"} and len(after) > len(before)
    assert after[:len(before)] == [{**r, **{k: "" for k in after[0].keys() - r.keys()}} for r in before]
    assert torch.load(runs[1] / "checkpoint.pt", weights_only=True)["train"]["epochs"] == 2
    ckpt = runs[1] / "lightning" / "last.ckpt"
    assert cli(["train", "fit", *common, "trainer.max_epochs=3", "optim.lr=1e-4", f"ckpt_path={ckpt}"]) == 0
    assert {r["epoch"] for r in _rows(runs[1])} == {"0", "1", "2"}
    assert len([p for p in base.iterdir() if p.is_dir() and not p.is_symlink()]) == 2  # no new run


def test_eval_names_the_non_empty_splits_and_prints_its_table(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli(["train", "fit", f"data={dataset}", f"run_dir={run}", "eval_after_fit=false", *TINY]) == 0
    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    man = json.loads((data / "manifest.json").read_text())
    man["splits"]["test"]["samples"] = 0
    (data / "manifest.json").write_text(json.dumps(man))
    capsys.readouterr()
    assert cli(["train", "eval", f"ckpt={run / 'checkpoint.pt'}", f"data={data}", "split=test"]) == 2
    err = _err(capsys)
    assert "split 'test' holds no samples" in err and "train (" in err and "test_unseen (" in err
    assert cli(["train", "eval", f"ckpt={run / 'checkpoint.pt'}", f"data={dataset}", "split=test_unseen",
                f"out={tmp_path / 'ev'}"]) == 0
    out = capsys.readouterr().out
    assert "per_step:" in out and "balanced_accuracy" in out  # the per-step table, not only JSON


def test_progress_in_a_log_file_is_one_line_per_interval(dataset, tmp_path, capfd):
    over = [x for x in TINY if "enable_progress_bar" not in x and "max_epochs" not in x]
    assert cli(["train", "fit", f"data={dataset}", f"run_dir={tmp_path / 'run'}", "eval_after_fit=false",
                "trainer.max_epochs=2", *over]) == 0
    out = capfd.readouterr().out  # captured: stdout is not a terminal
    assert "[train] epoch 1/2" in out and "[train] epoch 2/2" in out
    assert "\r" not in out


def test_wandb_mode_is_left_to_wandb(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = {"HOME": str(home)}
    assert wandb_mode({}, env) == "offline"  # no credentials anywhere
    assert wandb_mode({}, {**env, "WANDB_MODE": "online"}) == "online"  # wandb's own setting wins
    assert wandb_mode({}, {**env, "WANDB_MODE": "disabled"}) == "disabled"
    assert wandb_mode({}, {**env, "WANDB_API_KEY": "x" * 40}) == "online"
    (home / ".netrc").write_text("machine api.wandb.ai\n  login user\n  password " + "k" * 40 + "\n")
    (home / ".netrc").chmod(0o600)
    assert wandb_mode({}, env) == "online"  # what `wandb login` leaves
    assert wandb_mode({}, {**env, "WANDB_BASE_URL": "https://wandb.example.org"}) == "offline"  # another host
    assert wandb_mode({"wandb_mode": "offline"}, {**env, "WANDB_MODE": "online"}) == "offline"  # forced


@pytest.mark.parametrize("preset, widths, epochs", [("dr_cpu", [32, 64, 128], 50), ("dr_thesis", [64, 128, 256], 50)])
def test_the_chapter_v_presets_compose(preset, widths, epochs, tmp_path, capsys, monkeypatch):
    import yaml

    monkeypatch.chdir(tmp_path)
    assert cli(["train", "fit", "model=deformable_rigid", f"experiment={preset}", "data=DATA", "--cfg", "job"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["model"]["family"] == "deformable_rigid" and cfg["model"]["pointnet_widths"] == widths
    assert cfg["trainer"]["max_epochs"] == epochs and cfg["experiment_name"] == preset
    assert not (tmp_path / "runs").exists()
