"""The three tactile families train (docs/tactile.md, "Tactile models"): a tiny fit of each CPU preset lowers
its loss, its checkpoint reloads to the same predictions, the evaluation reports the page's metrics beside
the trivial baseline, and the wrench model's contact flag is chosen on val and kept in the checkpoint."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from conftest import DATA


def _losses(run):
    rows = list(csv.DictReader(open(run / "csv" / "metrics.csv")))
    return [float(r["train/loss"]) for r in rows if r.get("train/loss")]


@pytest.mark.parametrize("family", ["tactile_depth", "tactile_displacement", "tactile_wrench"])
def test_the_fit_lowers_the_loss_and_the_checkpoint_reloads_to_the_same_predictions(family, tactile_runs,
                                                                                  tactile_data):
    from contactkit.datasets.loader import ShardDataset
    from contactkit.train.checkpoint import load_model
    from contactkit.train.tactile_depth import batches

    run = tactile_runs[family]
    losses = _losses(run)
    assert len(losses) >= 4 and losses[-1] < losses[0], losses
    model, ckpt = load_model(run / "checkpoint.pt")
    again, _ = load_model(run / "checkpoint.pt")
    assert ckpt["family"] == family and ckpt["data"]["kind"] == DATA[family]
    data = tactile_data / "datasets" / DATA[family]
    b = next(batches(data, "test_unseen", 64))
    names = ("image", "reference") if family == "tactile_depth" else (
        "image_left", "image_right", "reference_left", "reference_right", "start_left", "start_right")
    with torch.no_grad():
        a, c = model(*(b[k] for k in names)), again(*(b[k] for k in names))
    assert torch.equal(a, c) and torch.isfinite(a).all()
    assert a.shape == ((len(b["image"]), 24, 32) if family == "tactile_depth" else (len(b[names[0]]), 6))
    assert len(list(ShardDataset(data, "val", shuffle=False))) > 0


def test_depth_evaluation_reports_contact_mae_beside_the_train_mean_map_and_the_mask_iou(tactile_runs):
    m = json.loads((tactile_runs["tactile_depth"] / "eval" / "metrics.json").read_text())
    assert m["split"] == "test_unseen" and m["frames"] > 0 and m["contact_pixels"] > 0
    for k in ("mae_contact_mm", "baseline_mae_contact_mm", "mae_contact_ratio", "mask_iou", "cloud_points"):
        assert m[k] is not None and np.isfinite(m[k]), k
    assert m["mae_contact_ratio"] == pytest.approx(m["mae_contact_mm"] / m["baseline_mae_contact_mm"])
    assert 0.0 <= m["mask_iou"] <= 1.0 and m["cloud_points"] > 0  # the tiny fit already finds contact
    assert set(m["groups"]) <= {f"object={n}" for n in ("slanted_rectangle", "wrench", "screwdriver")}
    assert (tactile_runs["tactile_depth"] / "eval" / "tactile_depth.png").is_file()


def test_depth_deprojection_puts_the_label_cloud_on_the_fixture_mesh(tactile_data):
    """De-projecting the label depth with the sample's calibration lands on the object's surface: the points
    are at most one pixel's footprint from the gel plane moved by the depth, inside the gel's extent."""
    from contactkit.models.tactile import deproject, pixel_points_G
    from contactkit.train.tactile_depth import batches

    b = next(batches(tactile_data / "datasets" / "tactile_depth", "train", 8))
    clouds = deproject(b["depth"], b["X_PG"], b["gel_size_m"], b["image_axes_G"], 1e-5)
    for i, c in enumerate(clouds):
        assert len(c) == int(b["mask"][i].sum())
        # back into G: z is minus the depth, x-y the pixel centre
        X = b["X_PG"][i].double()
        p_G = (c - X[:3, 3]) @ X[:3, :3]
        pix = pixel_points_G(24, 32, b["gel_size_m"][i:i + 1], b["image_axes_G"][i:i + 1])[0][b["mask"][i]]
        np.testing.assert_allclose(p_G[:, :2].numpy(), pix[:, :2].numpy(), atol=1e-9)
        np.testing.assert_allclose(-p_G[:, 2].numpy(), b["depth"][i][b["mask"][i]].double().numpy(), atol=1e-9)


@pytest.mark.parametrize("family,groups", [("tactile_displacement", ("rot", "trans")),
                                           ("tactile_wrench", ("force", "torque"))])
def test_grasp_evaluation_reports_each_group_against_the_label_std(family, groups, tactile_runs):
    m = json.loads((tactile_runs[family] / "eval" / "metrics.json").read_text())
    assert m["samples"] > 0
    for g in groups:
        e = m[g]
        assert e["rmse"] >= 0 and e["label_std"] > 0 and e["ratio_to_std"] == pytest.approx(e["rmse"] / e["label_std"])
        assert e["baseline_rmse"] > 0 and len(e["mae_per_component"]) == 3


def test_the_contact_flag_is_chosen_on_val_and_travels_in_the_checkpoint(tactile_runs, tactile_data):
    from contactkit.train.checkpoint import load_model
    from contactkit.train.tactile_grasp import IMAGES, choose_contact_flag
    from contactkit.train.tactile_depth import batches

    m = json.loads((tactile_runs["tactile_wrench"] / "eval" / "metrics.json").read_text())
    flag = m["contact_flag"]
    assert flag["chosen_on_val"] and flag["eps"] > 0 and all(s > 0 for s in flag["scale"])
    assert 0.0 <= m["contact_flag_accuracy"] <= 1.0
    model, ckpt = load_model(tactile_runs["tactile_wrench"] / "checkpoint.pt")
    assert bool(ckpt["state_dict"]["flag_chosen"]) and float(ckpt["state_dict"]["flag_eps"]) == pytest.approx(flag["eps"])
    # the chosen ε is the best threshold on val for the kept weights' wrench norms
    b = next(batches(tactile_data / "datasets" / "tactile_grasp", "val", 256))
    with torch.no_grad():
        w = model(*(b[k] for k in IMAGES)).numpy()
    s, eps = choose_contact_flag(w, b["contact"].numpy(), model.target_std.numpy())
    np.testing.assert_allclose(s, model.flag_scale.numpy(), rtol=1e-5)
    assert eps == pytest.approx(float(model.flag_eps), rel=1e-5)
    acc = np.mean((np.linalg.norm(w / s, axis=-1) > eps) == b["contact"].numpy())
    assert acc >= max(b["contact"].numpy().mean(), 1 - b["contact"].numpy().mean()) - 1e-9


def test_choose_contact_flag_separates_a_clean_case():
    from contactkit.train.tactile_grasp import choose_contact_flag

    rng = np.random.default_rng(0)
    free = rng.normal(0, 0.01, (50, 6))
    loaded = rng.normal(0, 0.01, (50, 6)) + np.array([2.0, 0, 0, 0, 0.1, 0])
    w = np.concatenate([free, loaded])
    contact = np.r_[np.zeros(50, bool), np.ones(50, bool)]
    s, eps = choose_contact_flag(w, contact, np.full(6, 0.1))  # the floor, 1 % of it, is below the noise
    np.testing.assert_allclose(s, free.std(0))
    assert np.all((np.linalg.norm(w / s, axis=-1) > eps) == contact)


def test_a_model_for_other_images_says_which_setting_to_change(tactile_data, tmp_path, capsys):
    from contactkit.cli import main

    assert main(["train", "fit", "model=tactile_wrench", f"data={tactile_data / 'datasets' / 'tactile_grasp'}",
              "experiment=tactile_wrench_cpu", f"run_dir={tmp_path / 'r'}", "logger=csv",
              "trainer.enable_progress_bar=false", "model.channels=[4]", "trainer.max_epochs=1"]) != 0
    err = capsys.readouterr().err
    assert "24, 32, 3]" in err and "model.image_size=[160,120]; set it to the data's" in err


def test_grasp_samples_carry_their_grasps_first_frame_as_the_start_frames(tactile_data):
    """tactile_grasp v2: start_<side> is the image of the same episode and grasp with the earliest stamp."""
    from collections import defaultdict

    from contactkit.datasets.loader import ShardDataset

    samples = [s for split in ("train", "val", "test_unseen")
               for s in ShardDataset(tactile_data / "datasets" / "tactile_grasp", split, shuffle=False)]
    by_grasp = defaultdict(list)
    for s in samples:
        by_grasp[(s["__key__"].split("__")[0], int(s["grasp"]))].append(s)
    moved = 0
    for group in by_grasp.values():
        first = min(group, key=lambda s: int(s["t_ns"]))
        for s in group:
            for side in ("left", "right"):
                np.testing.assert_array_equal(s[f"start_{side}"], first[f"image_{side}"])
            moved += int(not np.array_equal(s["image_left"], s["start_left"]))
    assert len(by_grasp) > 3 and moved > 0  # grasps with several frames: their later frames differ from the start
