"""The NDCF experiment plans of docs/results: presets, the variants trained, the inference grid, the
held-out and dev presses, and the runs each page reads."""

from __future__ import annotations

PRESETS = {
    # at most 200 presses, about 6k query points per step, training within 60 min on 2 cores.
    # train_minutes: each method's budget; NDCF spends contact_minutes of it in stage=contact.
    "cpu": {"presses": 200, "rotations": 4, "pretrain_epochs": 30, "train_minutes": 45.0, "contact_minutes": 15.0,
            "snapshot_minutes": 5, "contact_snapshot_minutes": 3, "limit": None},
    "quick": {"presses": 12, "rotations": 2, "pretrain_epochs": 2, "train_minutes": 1.5, "contact_minutes": 0.5,
              "snapshot_minutes": 0.3, "contact_snapshot_minutes": 0.2, "limit": 3},
    # --quick: end to end in seconds on tiny data (a test runs it); the figures mean nothing. Three coarse presses
    # (one each in train, val and test, by name; none pruned), one rotation copy, narrow networks trained a few steps in this process,
    # a weight snapshot after every step, one press per evaluation and a two-setting inference grid.
    "tiny": {"presses": 3, "rotations": 1, "pretrain_epochs": 4, "train_minutes": 0.0, "contact_minutes": 0.0,
             "snapshot_minutes": 1e-9, "contact_snapshot_minutes": 1e-9, "limit": 1, "in_process": True,
             "generate": ["workers=0", "+generate.press.terrain_cell=0.004"],
             "label": ["workers=0", "ndcf_label.params.n_query=4000", "ndcf_label.params.n_surface=3000",
                       "ndcf_label.params.n_nominal=2000", "samples.min_contact_area=1e-8",
                       "+samples.split.holdout.val=[press_00001]", "+samples.split.holdout.test=[press_00002]"],
             "fit": ["++trainer.max_epochs=1", "batch_size=2", "++trainer.max_time=null", "++trainer.log_every_n_steps=1"],
             "ndcf": ["++model.n_query=256", "++model.n_surface=128", "++model.n_nominal=256", 
 "++model.hyper_hidden=[16]",
                      "++model.contact_partial=128", "++model.normalize_wrench=false", "++eval.limit=1", "++eval.resolution=24", "++eval.steps=5",
                      "++eval.patch_samples=2000", "++eval.n_partial=256", "++eval.select_eps=[0.0,0.3]"],
             "baseline": ["++model.n_partial=128", "++model.encoder_widths=[16,32]", "++model.bottleneck=32",
                          "++model.decoder_hidden=[32]", "++model.n_surface_out=256", "++model.n_patch_out=32",
                          "++model.n_surface_target=256", "++model.n_patch_target=32", "++eval.limit=1",
                          "++eval.mesh_depth=4"],
             "grid": {"select_eps": [0.0, 0.3], "select_eta": [1e-3], "select_steps": [5]}},
}

# stage=train variants of ours for --extras (docs/ndcf.md): name -> overrides; each is
# RUNS/ndcf_cpu_train_<name>, trained for stage=train's budget and reported in the variants table.
TRAIN_VARIANTS = {
    "detach": ["model.contact_detach=true"],
    "geometry": ["model.contact_detach=true", "model.contact_inputs=geometry"],
    "wrenchonly": ["model.contact_reads_code=false"],
    "dropout": ["model.contact_code_dropout=0.5"],
    "ema": ["optim.ema_decay=0.999"],
    "dropout_ema": ["model.contact_code_dropout=0.5", "optim.ema_decay=0.999"],
    "ema_slow": ["optim.ema_decay=0.9995"],
    "wrenchline": ["model.contact_inputs=wrench_line"],
    "wrenchline_ema": ["model.contact_inputs=wrench_line", "optim.ema_decay=0.999"],
    "wrenchline_only": ["model.contact_inputs=wrench_line", "model.contact_reads_code=false"],
    "wrenchline_only_ema": ["model.contact_inputs=wrench_line", "model.contact_reads_code=false",
                            "optim.ema_decay=0.999"],
    # Run-to-run noise: the thesis's settings and the wrench-line T with EMA again, another seed.
    "seed1": ["seed=1"],
    "wrenchline_ema_seed1": ["model.contact_inputs=wrench_line", "optim.ema_decay=0.999", "seed=1"],
    # T also reads the indentation O(q) (docs/ndcf.md), twice: seeds 0 and 1.
    "wrenchline_indent": ["model.contact_inputs=wrench_line_indent"],
    "wrenchline_indent_seed1": ["model.contact_inputs=wrench_line_indent", "seed=1"],
    # T also reads a PointNet code of the partial cloud (docs/ndcf.md).
    "cloud": ["model.contact_cloud=true"],
}
EXTRAS = ("baseline_template", "ndcf_band", *(f"ndcf_train_{n}" for n in TRAIN_VARIANTS))
# NDCF's inference settings, picked on the val presses for each run's kept weights (4.4.2: η of Eq. 4.6, ε
# and the number of latent steps, by grid search); the kept weights themselves are picked with the ε grid of
# the experiment's eval section alone, every snapshot at the preset's η and steps.
INFERENCE_GRID = {"select_eps": [0.05, 0.1, 0.2, 0.3, 0.5], "select_eta": [1e-4, 1e-3, 1e-2],
                  "select_steps": [50, 100, 200]}

METRICS = ("geometry_cd_mm2", "iou", "patch_cd_mm2")
LABELS = {"geometry_cd_mm2": "deformed CD mm²", "iou": "IoU", "patch_cd_mm2": "patch CD mm²"}
BIG = 50.0  # mm²: a patch CD over this is a patch in the wrong place (docs/results/ndcf.md, press table)

DEV_START, DEV_PRESSES = 350, 100  # after the held-out presses (200–349)
# The variants the dev page scores by default (those trained): the lowest held-out mean of ndcf_heldout.md,
# T reading the indentation too, and T reading the partial cloud.
DEV_VARIANTS = ("wrenchline", "wrenchline_indent", "wrenchline_indent_seed1", "cloud")

MIRROR_NDCF = ["model=ndcf", "experiment=ndcf_cpu", "stage=train", "trainer.max_epochs=100000"]
MIRROR_BASELINE = ["model=ndcf_baseline", "experiment=ndcf_baseline_cpu"]
# key -> (label, run dir under the work folder, training overrides or None for a run of the ndcf page)
MIRROR_RUNS = {
    "baseline": ("4.5.1 baseline", "runs/ndcf_baseline_cpu", None),
    "ndcf": ("NDCF (reported in ndcf.md)", "runs/ndcf_cpu_train", None),
    "ndcf_ema": ("NDCF, EMA 0.999", "runs/ndcf_cpu_train_ema", None),
    "ndcf_wrenchline": ("NDCF, wrench-line T", "runs/ndcf_cpu_train_wrenchline", None),
    "baseline_mirror": ("4.5.1 baseline", "mirror/runs/ndcf_baseline_cpu_mirror", MIRROR_BASELINE),
    "ndcf_mirror": ("NDCF", "mirror/runs/ndcf_cpu_train_mirror", MIRROR_NDCF),
    "ndcf_ema_mirror": ("NDCF, EMA 0.999", "mirror/runs/ndcf_cpu_train_mirror_ema",
                        [*MIRROR_NDCF, "optim.ema_decay=0.999"]),
    # T also reads the offset from the wrench's line of action (the lowest held-out mean of ndcf_heldout.md).
    "ndcf_wrenchline_mirror": ("NDCF, wrench-line T", "mirror/runs/ndcf_cpu_train_mirror_wrenchline",
                               [*MIRROR_NDCF, "model.contact_inputs=wrench_line"]),
}
# What a --quick run of the mirror page trains and reports (the tiny preset's work folder has the reported NDCF
# and the baseline, no variants): the two unmirrored runs and the same two on the mirrored presses.
MIRROR_QUICK_RUNS = ("baseline", "ndcf", "baseline_mirror", "ndcf_mirror")


def kept_run_candidates(runs):
    """(key, label, run dir) of every run a page may report, the baseline first, then NDCF as reported."""
    return [("baseline", "4.5.1 baseline", runs / "ndcf_baseline_cpu"),
            ("ndcf_train", "NDCF (`stage=train`, reported)", runs / "ndcf_cpu_train"),
            ("baseline_template", "template baseline", runs / "ndcf_baseline_template_cpu"),
            ("ndcf", "NDCF + `stage=contact` (not adopted)", runs / "ndcf_cpu_contact"),
            ("ndcf_band", "NDCF + `stage=contact` with a 1.5 mm band (not adopted)", runs / "ndcf_cpu_contact_band"),
            *((f"ndcf_train_{n}", f"NDCF variant `{n}`: " + " ".join(opts), runs / f"ndcf_cpu_train_{n}")
              for n, opts in TRAIN_VARIANTS.items())]


def hms(minutes: float) -> str:
    """Lightning's ``DD:HH:MM:SS`` for a budget in minutes."""
    s = int(round(minutes * 60))
    return f"00:{s // 3600:02d}:{s % 3600 // 60:02d}:{s % 60:02d}"
