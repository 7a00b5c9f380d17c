"""Every ch. IV preset composes into configs the ndcf families accept (no data needed)."""

from __future__ import annotations

import pytest

from contactkit.train.fit import compose
from contactkit.train.runs import run_base
from contactkit.train.ndcf import InferenceConfig, NdcfRunConfig, model_config_from


@pytest.mark.parametrize("experiment, stage", [("ndcf_pretrain_cpu", "pretrain"), ("ndcf_cpu", "train"),
                                               ("ndcf_thesis", "train")])
def test_ndcf_presets_compose(experiment, stage):
    cfg = compose("train", ["model=ndcf", f"experiment={experiment}", "data=/nowhere"])
    run = NdcfRunConfig.from_model_section(cfg["model"])
    assert run.stage == stage and cfg["model"]["stage"] == stage
    model_config_from(cfg["model"])  # raises on a key NdcfConfig does not know
    InferenceConfig.from_mapping(cfg.get("eval"))
    # The two stages of one experiment get their own run directories; train finds pretrain's.
    assert run_base(cfg).name == f"{cfg['experiment_name']}_{stage}"
    assert run_base(cfg, "pretrain").name == f"{cfg['experiment_name']}_pretrain"


def test_cpu_preset_sizes_match_the_issue():
    cfg = compose("train", ["model=ndcf", "experiment=ndcf_cpu", "data=/nowhere"])
    per_step = cfg["batch_size"] * (cfg["model"]["n_query"] + cfg["model"]["n_surface"])
    assert 5000 <= per_step <= 7000  # "about 6k query points per step"
    assert cfg["eval"]["n_partial"] == 1024 and cfg["eval"]["resolution"] == 64


def test_baseline_preset_composes():
    from contactkit.train.ndcf_baseline import model_config_from as baseline_config

    cfg = compose("train", ["model=ndcf_baseline", "experiment=ndcf_baseline_cpu", "data=/nowhere"])
    assert cfg["model"]["family"] == "ndcf_baseline" and cfg["trainer"]["max_time"]
    assert baseline_config(cfg["model"]).n_surface_out == 1024


def test_wrench_standardisation_lives_in_the_config_and_survives_a_checkpoint():
    import dataclasses

    import torch

    from contactkit.errors import ContactkitError
    from contactkit.models.ndcf import NdcfConfig, NdcfModel
    from contactkit.train.ndcf import load_model

    cfg = NdcfConfig(wrench_mean=(0.0, 0.0, -1.0, 0.0, 0.0, 0.0), wrench_std=(0.3, 0.3, 0.7, 0.002, 0.002, 0.001))
    model = NdcfModel(cfg, n_trials=2)
    w = torch.tensor([[0.3, 0.0, -1.0, 0.002, 0.0, 0.0]])
    standard = torch.tensor([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    assert torch.allclose(model.encode_wrench(w), model.wrench_encoder(standard))
    saved = {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()},
             "n_trials": 2, "stage": "train"}
    again = load_model(saved, model.state_dict(), {})
    assert torch.allclose(again.encode_wrench(w), model.encode_wrench(w))
    assert "wrench_std" not in model.state_dict()  # older checkpoints without it still load
    assert torch.equal(NdcfModel(NdcfConfig()).wrench_std, torch.ones(6))
    with pytest.raises(ContactkitError, match="wrench_std"):
        NdcfModel(NdcfConfig(wrench_mean=(0.0,) * 6, wrench_std=(0.0,) * 6))
