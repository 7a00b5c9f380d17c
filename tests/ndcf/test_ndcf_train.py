"""The ndcf family through the training scaffold: stage=pretrain, then stage=train, then eval (thesis 4.3–4.5).

Runs on the three real Drake presses of the shared fixture (12 trials with the
rotation copies), a few steps each: it checks the plumbing (the pretrained O
is loaded and frozen, the codes are one per train trial, the checkpoint loads
with weights_only, eval writes Table 4.1/4.2 and pictures), not accuracy,
which docs/results/ndcf.md measures.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("pydrake")

from contactkit.errors import ContactkitError  # noqa: E402
from contactkit.train.checkpoint import load_checkpoint, load_model  # noqa: E402
from contactkit.train.fit import compose, evaluate, fit  # noqa: E402

TINY = ["model=ndcf", "trainer.max_epochs=2", "batch_size=2", "model.n_query=256", "model.n_surface=128",
        "model.n_nominal=256", "logger=csv", "trainer.enable_progress_bar=false", "eval_split=train",
        "+eval.limit=1", "+eval.resolution=24", "+eval.steps=5", "+eval.patch_samples=2000"]


@pytest.fixture(scope="module")
def trained(press_job, tmp_path_factory):
    _, out, _, _ = press_job
    data = out / "datasets" / "ndcf"
    root = tmp_path_factory.mktemp("ndcf-runs")
    pre = fit(compose("train", [*TINY, f"data={data}", "stage=pretrain", f"run_dir={root / 'pre'}"]))
    train = fit(compose("train", [*TINY, f"data={data}", "stage=train", f"run_dir={root / 'train'}",
                                  f"model.pretrained={pre['checkpoint']}"]))
    return data, pre, train


def test_pretrain_then_train_keeps_o_frozen_and_one_code_per_train_trial(trained):
    data, pre, train = trained
    pre_ck, ck = load_checkpoint(Path(pre["checkpoint"])), load_checkpoint(Path(train["checkpoint"]))
    assert pre_ck["model_config"]["stage"] == "pretrain" and ck["model_config"]["stage"] == "train"
    for k, v in pre_ck["state_dict"].items():
        if k.startswith("object."):
            assert torch.equal(ck["state_dict"][k], v), f"{k} changed in stage=train (O must stay frozen)"
    changed = [k for k, v in pre_ck["state_dict"].items()
               if k.startswith(("deform.", "contact.", "wrench_encoder.")) and not torch.equal(ck["state_dict"][k], v)]
    assert changed, "stage=train did not train D, T or E"
    manifest = json.loads((data / "manifest.json").read_text())
    n_train = len(manifest["ndcf"]["trials"]["train"])
    assert ck["state_dict"]["codes.weight"].shape == (n_train, 16) and ck["model_config"]["n_trials"] == n_train
    model, _ = load_model(Path(train["checkpoint"]))
    assert not model.training


def test_eval_writes_tables_and_pictures(trained):
    _, _, train = trained
    m = train["metrics"]
    run = Path(train["run_dir"])
    assert m["family"] == "ndcf" and m["trials"] == 1
    assert 0.0 <= m["iou"] <= 1.0 and m["geometry_cd_mm2"] > 0 and np.isfinite(m["infer_s"])
    table = (run / "eval" / "table.md").read_text()
    assert "deformed CD mm²" in table and "inference s" in table and "NDCF (all)" in table
    assert m["plots"] and all((run / "eval" / p).stat().st_size > 5000 for p in m["plots"])
    rows = json.loads((run / "eval" / "trials.json").read_text())
    assert len(rows) == 1 and rows[0]["key"].endswith("__000000")


def test_pretrain_checkpoint_evaluates_the_nominal_sdf(trained):
    data, pre, _ = trained
    m = evaluate(Path(pre["checkpoint"]), data, split="train")
    assert m["stage"] == "pretrain" and 0 < m["nominal_sdf_mae_mm"] < 50


def _refused(data, run_dir, match: str, *over: str) -> None:
    """A TINY fit on ``data`` with ``over`` stops with a ContactkitError matching ``match``."""
    with pytest.raises(ContactkitError, match=match):
        fit(compose("train", [*TINY, f"data={data}", f"run_dir={run_dir}", *over]))


def test_stage_train_without_a_pretrained_o_is_refused(trained, tmp_path):
    data, _, _ = trained
    _refused(data, tmp_path / "x", "stage=pretrain", "stage=train", "experiment_name=never_pretrained")
    _refused(data, tmp_path / "y", "model.stage", "stage=finetune")


def test_eps_is_selected_on_a_split_and_the_default_eps_reported_beside_it(trained, tmp_path):
    data, _, train = trained
    m = evaluate(Path(train["checkpoint"]), data, split="train", out_dir=tmp_path / "eval",
                 eval_overrides={"select_eps": [0.05, 0.95], "select_split": "train", "limit": 1})
    sel = m["eps_selection"]
    assert sel["eps"] in (0.05, 0.95) and set(sel["val_patch_cd_mm2"]) == {"0.05", "0.95"}
    assert m["inference"]["eps"] == sel["eps"] and "test_patch_cd_mm2_at_0.2" in sel
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["eps_selection"]["eps"] == sel["eps"]


def test_eta_steps_and_eps_are_selected_as_a_grid_on_a_split(trained, tmp_path):
    """4.4.2: η, ε and the number of latent steps picked on a validation split; evaluation then uses them."""
    data, _, train = trained
    m = evaluate(Path(train["checkpoint"]), data, split="train", out_dir=tmp_path / "eval",
                 eval_overrides={"select_eps": [0.0, 0.95], "select_eta": [1e-3, 10.0], "select_steps": [1, 6],
                                 "select_split": "train", "limit": 1})
    sel = m["eps_selection"]
    grid = sel["grid"]
    assert {(g["eta"], g["steps"], g["eps"]) for g in grid} == {
        (eta, st, e) for eta in (1e-3, 10.0) for st in (1, 6) for e in (0.0, 0.95)}
    best = min(grid, key=lambda g: g["val_patch_cd_mm2"])
    assert (sel["eta"], sel["steps"], sel["eps"]) == (best["eta"], best["steps"], best["eps"])
    assert (m["inference"]["eta"], m["inference"]["steps"], m["inference"]["eps"]) == (
        sel["eta"], sel["steps"], sel["eps"])
    # The settings change the inferred code, so the grid's values differ between them (ε = 0: the whole surface).
    assert len({round(g["val_patch_cd_mm2"], 6) for g in grid if g["eps"] == 0.0}) > 1
    with pytest.raises(ContactkitError, match="needs presses in split 'nope'"):
        evaluate(Path(train["checkpoint"]), data, split="train", out_dir=tmp_path / "e2",
                 eval_overrides={"select_eta": [1e-3], "select_split": "nope", "limit": 1})


@pytest.mark.parametrize("experiment, extra", [
    ("ndcf_pretrain_cpu", []),
    ("ndcf_cpu", ["stage=train"]),
    ("ndcf_cpu", ["stage=train", "model.normalize_wrench=true"]),
    ("ndcf_cpu", ["stage=contact"]),
    ("ndcf_baseline_cpu", ["model=ndcf_baseline"]),
    ("ndcf_baseline_template_cpu", ["model=ndcf_baseline"]),
])
def test_every_ndcf_cpu_preset_trains_one_step(experiment, extra, trained, tmp_path):
    data, pre, train = trained
    over = [f"data={data}", "model=ndcf", f"experiment={experiment}", *extra, f"run_dir={tmp_path / 'run'}",
            "logger=csv", "trainer.enable_progress_bar=false", "+trainer.limit_train_batches=1",
            "trainer.max_epochs=1", "eval_after_fit=false", "batch_size=2"]
    if "stage=train" in extra:
        over.append(f"model.pretrained={pre['checkpoint']}")
    if "stage=contact" in extra:
        over.append(f"model.trained={train['checkpoint']}")
    res = fit(compose("train", over))
    ck = load_checkpoint(Path(res["checkpoint"]))
    assert ck["train"]["steps"] == 1 and ck["config"]["experiment_name"] == experiment.replace("_pretrain", "")
    if "model.normalize_wrench=true" in extra:  # E's input standardised with the dataset's wrench statistics
        stats = json.loads((data / "stats.json").read_text())["fields"]["wrench"]
        assert ck["model_config"]["wrench_mean"] == pytest.approx(stats["mean"])
        assert len(ck["model_config"]["wrench_std"]) == 6 and min(ck["model_config"]["wrench_std"]) > 0


def _fit_with_snapshots(data: Path, run: Path) -> list[Path]:
    """A short baseline fit keeping a snapshot every 30 ms; its snapshots, by step."""
    fit(compose("train", [f"data={data}", "model=ndcf_baseline", "experiment=ndcf_baseline_cpu",
                          f"run_dir={run}", "logger=csv", "trainer.enable_progress_bar=false", "batch_size=2",
                          "trainer.max_epochs=2", "trainer.max_time=null", "eval_after_fit=false",
                          "snapshot_minutes=0.0005", "+eval.limit=1", "+eval.mesh_depth=4"]))
    return sorted((run / "snapshots").glob("snap-*.ckpt"), key=lambda p: int(p.stem.rsplit("=", 1)[1]))


def test_select_keeps_the_snapshot_with_the_best_validation_metric(trained, tmp_path):
    from contactkit.train.select import select_snapshot

    data, _, _ = trained
    run = tmp_path / "run"
    snaps = _fit_with_snapshots(data, run)
    assert len(snaps) >= 2, "a 30 ms snapshot interval over 2 epochs gives several snapshots"
    with pytest.raises(ContactkitError, match="not a number"):
        select_snapshot(run, data, metric="no_such_metric", split="train")
    rec = select_snapshot(run, data, metric="patch_cd_mm2", split="train")
    cands = rec["candidates"]
    assert [c["name"] for c in cands] == [p.stem for p in snaps] + ["final"]
    assert rec["selected"] == min(cands, key=lambda c: c["patch_cd_mm2"])["name"]
    steps = [c["step"] for c in cands]
    assert steps == sorted(steps) and all(0 <= c["train_seconds_total"] for c in cands[:-1])
    # Beside each snapshot, fit wrote its step and training seconds; the candidates carry those seconds.
    clocks = [json.loads(p.with_suffix(".json").read_text()) for p in snaps]
    assert [c["step"] for c in clocks] == [int(p.stem.rsplit("=", 1)[1]) for p in snaps] == steps[:-1]
    seconds = [c["train_seconds_total"] for c in clocks]
    assert seconds == sorted(seconds) and seconds[0] > 0
    assert [c["train_seconds_total"] for c in cands[:-1]] == pytest.approx(seconds)
    assert load_checkpoint(Path(cands[0]["checkpoint"]))["train"]["train_seconds_from"] == "snapshot"
    chosen = load_checkpoint(run / "selected" / "checkpoint.pt")
    source = load_checkpoint(Path(next(c["checkpoint"] for c in cands if c["name"] == rec["selected"])))
    assert chosen["train"]["selected_from"] == rec["selected"]
    assert all(torch.equal(chosen["state_dict"][k], v) for k, v in source["state_dict"].items())
    # Snapshots are different weights (training moved between them).
    first = load_checkpoint(Path(cands[0]["checkpoint"]))["state_dict"]
    last = load_checkpoint(run / "checkpoint.pt")["state_dict"]
    assert any(not torch.equal(first[k], last[k]) for k in last)
    # A second selection reuses the candidates' metrics instead of evaluating again.
    m0 = (run / "snapshots" / cands[0]["name"] / "eval" / "metrics.json").stat().st_mtime_ns
    assert select_snapshot(run, data, metric="patch_cd_mm2", split="train")["selected"] == rec["selected"]
    assert (run / "snapshots" / cands[0]["name"] / "eval" / "metrics.json").stat().st_mtime_ns == m0


@pytest.mark.slow  # long; make test-slow runs it (the default suite's time budget)
def test_select_scales_the_run_time_by_steps_for_a_snapshot_without_its_clock(trained, tmp_path):
    """Runs fitted before fit wrote snap-….json: the snapshot's seconds are the run's share by steps."""
    from contactkit.train.select import select_snapshot

    data, _, _ = trained
    run = tmp_path / "run"
    snap = _fit_with_snapshots(data, run)[0]
    snap.with_suffix(".json").unlink()
    rec = select_snapshot(run, data, metric="patch_cd_mm2", split="train")
    first = next(c for c in rec["candidates"] if c["name"] == snap.stem)
    total = load_checkpoint(run / "checkpoint.pt")["train"]
    assert first["train_seconds_total"] == pytest.approx(
        total["train_seconds_total"] * first["step"] / total["steps"])
    assert load_checkpoint(Path(first["checkpoint"]))["train"]["train_seconds_from"] == "steps"


def test_stage_contact_trains_t_alone_on_the_codes_evaluation_infers(trained, tmp_path):
    from contactkit.train.ndcf import InferenceConfig, predict
    from contactkit.train.ndcf_data import load_split

    data, _, train = trained
    res = fit(compose("train", [*TINY, f"data={data}", "stage=contact", f"run_dir={tmp_path / 'contact'}",
                                f"model.trained={train['checkpoint']}", "model.contact_band=0.002",
                                "model.contact_codes=2", "model.contact_partial=256", "+eval.n_partial=256",
                                "model.contact_lr=0.002"]))
    before, after = load_checkpoint(Path(train["checkpoint"])), load_checkpoint(Path(res["checkpoint"]))
    assert after["model_config"]["stage"] == "contact"
    assert set(before["state_dict"]) == set(after["state_dict"]), "the codes buffer is not a model weight"
    for k, v in before["state_dict"].items():
        same = torch.equal(after["state_dict"][k], v)
        assert same != k.startswith("contact."), f"{k}: only T's hypernetwork may change in stage=contact"
    # Only T changed, and evaluation seeds per trial: the geometry metrics are the stage=train model's.
    m0 = evaluate(Path(train["checkpoint"]), data, split="train", out_dir=tmp_path / "e0",
                  eval_overrides={"n_partial": 256})
    assert res["metrics"]["geometry_cd_mm2"] == pytest.approx(m0["geometry_cd_mm2"], rel=1e-4)
    assert res["metrics"]["iou"] == pytest.approx(m0["iou"], abs=2e-3)
    # The codes it trained on: code 0 of a trial is the one evaluation infers for that trial.
    lightning = torch.load(tmp_path / "contact" / "lightning" / "last.ckpt", map_location="cpu", weights_only=True)
    codes = lightning["state_dict"]["contact_codes"]
    n_train = len(json.loads((data / "manifest.json").read_text())["ndcf"]["trials"]["train"])
    assert codes.shape == (n_train, 2, 16) and bool(lightning["state_dict"]["contact_codes_ready"])
    groups = lightning["optimizer_states"][0]["param_groups"]
    assert len(groups) == 1 and groups[0]["lr"] == 0.002, "one optimiser group, T's, at model.contact_lr"
    model, _ = load_model(Path(train["checkpoint"]))
    trial = load_split(data, "train", limit=2)[1]
    phi = predict(model, trial, InferenceConfig(n_partial=256, resolution=16, patch_samples=200),
                  rng=int(trial["trial"]))["phi"]
    assert np.allclose(codes[1, 0].numpy(), phi, atol=1e-4)
    assert not torch.allclose(codes[1, 0], codes[1, 1]), "the second code comes from another resample"


def test_a_resumed_stage_contact_keeps_its_codes_and_does_not_infer_them_again(trained, tmp_path, capfd):
    data, _, train = trained
    run = tmp_path / "contact"
    over = [*TINY, f"data={data}", "stage=contact", f"run_dir={run}", f"model.trained={train['checkpoint']}",
            "model.contact_partial=128", "eval_after_fit=false"]
    fit(compose("train", [*over, "trainer.max_epochs=1"]))
    first = torch.load(run / "lightning" / "last.ckpt", map_location="cpu", weights_only=True)
    assert "inferring" in capfd.readouterr().out
    fit(compose("train", [*over, "trainer.max_epochs=2", f"resume={run / 'lightning' / 'last.ckpt'}"]))
    second = torch.load(run / "lightning" / "last.ckpt", map_location="cpu", weights_only=True)
    assert "inferring" not in capfd.readouterr().out
    assert second["epoch"] > first["epoch"]
    assert torch.equal(first["state_dict"]["contact_codes"], second["state_dict"]["contact_codes"])


def test_band_labels_mark_query_points_near_the_true_contact(trained):
    from contactkit.train.ndcf import band_labels
    from contactkit.train.ndcf_data import load_split

    data, _, _ = trained
    t = next(t for t in load_split(data, "train") if t["surface_contact"].any())
    pts, lab = band_labels(t, 0.002)
    assert len(pts) > 0 and (np.abs(t["query_sdf"]) < 0.002).sum() == len(pts)
    contact = t["surface_points"][t["surface_contact"]]
    d = np.sqrt(((pts[:, None, :] - contact[None]) ** 2).sum(-1)).min(1)  # brute force, independent of the KD-tree
    assert np.array_equal(lab, d < 0.002) and 0 < lab.sum() < len(lab)


def test_stage_contact_needs_a_stage_train_checkpoint(trained, tmp_path):
    data, pre, _ = trained
    _refused(data, tmp_path / "x", "stage=train first", "stage=contact", "experiment_name=never_trained")
    _refused(data, tmp_path / "y", "not an ndcf stage=train checkpoint", "stage=contact",
             f"model.trained={pre['checkpoint']}")
    _refused(data, tmp_path / "z", "contact_band", "stage=contact", "model.contact_band=-1")


def test_stage_train_with_t_reading_the_partial_cloud(trained, tmp_path):
    data, pre, _ = trained
    res = fit(compose("train", [*TINY, f"data={data}", "stage=train", f"run_dir={tmp_path / 'cloud'}",
                                f"model.pretrained={pre['checkpoint']}", "model.contact_cloud=true",
                                "model.n_cloud=64"]))
    ck = load_checkpoint(Path(res["checkpoint"]))
    assert ck["model_config"]["contact_cloud"] is True
    assert any(k.startswith("cloud_encoder.") for k in ck["state_dict"])
    assert res["metrics"]["trials"] == 1 and np.isfinite(res["metrics"]["iou"])
    # Inference encodes the partial cloud the code is inferred from: the patch probabilities are T's for it.
    from contactkit.train.ndcf import InferenceConfig, predict
    from contactkit.train.ndcf_data import load_split, partial_cloud

    model, _ = load_model(Path(res["checkpoint"]))
    t = load_split(data, "train", limit=1)[0]
    icfg = InferenceConfig(steps=3, resolution=16, patch_samples=500)
    p = predict(model, t, icfg, rng=4)
    partial = torch.as_tensor(partial_cloud(t, icfg.n_partial, rng=4))[None]
    with torch.no_grad():
        q = torch.as_tensor(p["surface_samples"], dtype=torch.float32)[None]
        w = torch.as_tensor(np.asarray(t["wrench"], np.float32))[None]
        ref = torch.sigmoid(model.contact_logit(q, torch.as_tensor(p["phi"])[None], w, model.encode_cloud(partial)))
    np.testing.assert_allclose(p["surface_prob"], ref[0].numpy(), rtol=1e-5, atol=1e-6)
    _refused(data, tmp_path / "contact", "does not train a T that reads the partial cloud", "stage=contact",
             f"model.trained={res['checkpoint']}")


def test_the_h1_probe_command_runs_on_a_trained_run(trained, tmp_path, capsys):
    import runpy
    import sys

    data, _, train = trained
    out = tmp_path / "h1.json"
    argv = ["ndcf_h1_probe.py", "--checkpoint", str(train["checkpoint"]), "--data", str(data), "--split", "train",
            "--limit", "1", "--train", "1", "--out", str(out), "eval.steps=2", "eval.resolution=16",
            "eval.patch_samples=500", "eval.restarts=2", "eval.cameras=[0,1,2]"]
    old = sys.argv
    try:
        sys.argv = argv
        with pytest.raises(SystemExit) as done:
            runpy.run_path(str(Path(__file__).resolve().parents[2] / "scripts" / "ndcf_h1_probe.py"), run_name="__main__")
    finally:
        sys.argv = old
    assert done.value.code == 0
    res = json.loads(out.read_text())
    assert res["inference"]["restarts"] == 2 and res["inference"]["cameras"] == [0, 1, 2]
    assert len(res["held_out"]) == 1 and len(res["train"]) == 1
    assert set(res["held_out"][0]["at"]) == {"inferred", "zero", "other_train_code"}
    printed = capsys.readouterr().out
    summary = json.loads(printed[printed.index("\n{") + 1:])  # the summary follows the progress lines
    assert summary == res["summary"] and summary["held_out"] == 1 and -1.0 <= summary["train_cosine_median"] <= 1.0


def test_model_contact_positive_share_reaches_the_training_batches(trained):
    from contactkit.datasets.handle import open_dataset
    from contactkit.train.ndcf import build
    from contactkit.train.ndcf_data import load_split

    data, pre, _ = trained
    trials = [t for t in load_split(data, "train") if t["surface_contact"].any()][:2]
    cfg = compose("train", [*TINY, f"data={data}", "stage=train", f"model.pretrained={pre['checkpoint']}",
                            "model.contact_positive_share=0.4"])
    module = build(cfg, open_dataset(data))
    batch = module.make_batch(trials, np.random.default_rng(0))
    assert batch["surface_contact"].shape == (2, 128)
    assert batch["surface_contact"].float().mean(1).tolist() == pytest.approx([51 / 128, 51 / 128])
