"""What contactkit ships, one table each: every stage, labeler, ingester, dataset kind and model family,
with the module that implements it.

This is the one place a newcomer reads to find a part, and the one place a new part is added (see
``docs/adding-a-family.md``). It names modules as strings and imports none of them: a table imports the
module behind a name on first :meth:`~contactkit.registry.Table.get`, and that module registers its entry
with the table's decorator (``@STAGES.register("pack")``). So the flow of imports stays one-way
(``docs/architecture.md``): the pipeline runs the generation stage that lives in ``sim/`` by its name, and
importing this module costs nothing.

``tests/test_catalog.py`` checks that each module exists, lives in the part the table allows, and
registers exactly the names declared for it; ``docs/architecture.md`` lists the same tables.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from contactkit.errors import ContactkitError
from contactkit.registry import Table

#: The packaged configs: ``pipeline/<job>.yaml`` (jobs), ``model/<family>.yaml``, ``experiment/…``.
CONFIG_DIR = Path(__file__).resolve().parent / "configs"

__all__ = ["STAGES", "LABELERS", "INGESTERS", "KINDS", "SAMPLE_BUILDERS", "FamilyDecl", "FAMILIES",
           "TRAIN_FAMILIES", "SERVE_FAMILIES", "family", "job_output_kinds", "job_hint_for_kind"]

#: Pipeline stages, by the name a job config's ``stages:`` list uses (``configs/pipeline/*.yaml``).
STAGES: Table = Table("pipeline stage", "name", {
    # the platform (docs/data-layout.md)
    "ingest": "contactkit.pipeline.stages",
    "sync": "contactkit.pipeline.stages",
    "label": "contactkit.pipeline.stages",
    "samples": "contactkit.pipeline.stages",
    "pack": "contactkit.pipeline.stages",
    # thesis ch. IV (docs/ndcf.md): FEM presses generated in sim/, labelled and packed in pipeline/
    "generate": "contactkit.sim.fem_stages",
    # thesis ch. V (docs/deformable-rigid.md): pushes/pivots generated in sim/
    "generate_push": "contactkit.sim.fem_stages",
    # thesis ch. VI (docs/tactile.md): the simulated GelSight grasp-and-poke lab
    "generate_tactile": "contactkit.sim.fem_stages",
    "ndcf_label": "contactkit.pipeline.ndcf_stages",
    "pack_ndcf": "contactkit.pipeline.ndcf_stages",
    # thesis ch. VII (docs/shear.md)
    "shear": "contactkit.pipeline.shear_stages",
    "shear_p95": "contactkit.pipeline.shear_stages",
    "annotate": "contactkit.pipeline.shear_stages",
    "pack_shear": "contactkit.pipeline.shear_stages",
    # thesis ch. V (docs/deformable-rigid.md): pushes and pivots of a block by a sponge
    "dr_label": "contactkit.pipeline.dr_stages",
    # thesis ch. VI (docs/tactile.md): labels of the tactile grasp-and-poke episodes
    "tactile_label": "contactkit.pipeline.tactile_stages",
})

#: Labelers the ``label`` stage runs, by its ``labeler:`` setting (docs/labelers.md).
LABELERS: Table = Table("labeler", "name", {
    "contact_line": "contactkit.pipeline.labelers.contact_line",
})

#: Ingesters, by the ``kind:`` of a raw episode's ``episode.yaml`` (docs/raw-format.md).
INGESTERS: Table = Table("ingester", "episode kind", {
    "robot": "contactkit.pipeline.ingest_robot",
    "fem_press": "contactkit.pipeline.ingest_fem",
    "fem_push": "contactkit.pipeline.ingest_fem_push",
})

#: Dataset kinds (schemas of training samples), by name (docs/data-layout.md).
KINDS: Table = Table("dataset kind", "name", {
    "ft_pose": "contactkit.datasets.kinds_builtin",
    "contact_dynamics": "contactkit.datasets.contact_dynamics",
    "shear": "contactkit.datasets.shear",
    "ndcf": "contactkit.datasets.ndcf",
    "deformable_rigid": "contactkit.datasets.deformable_rigid",
    "tactile_depth": "contactkit.datasets.tactile_depth",
    "tactile_grasp": "contactkit.datasets.tactile_grasp",
    "tacgraph": "contactkit.datasets.tacgraph",
})

#: What turns one ingested episode (and its labels) into samples of a kind, by kind: the ``samples``
#: stage's work. A kind only declares its fields; its builder lives in the pipeline.
SAMPLE_BUILDERS: Table = Table("sample builder", "dataset kind", {
    "ft_pose": "contactkit.pipeline.samples.ft_pose",
    "contact_dynamics": "contactkit.pipeline.samples.contact_dynamics",
    "shear": "contactkit.pipeline.samples.shear",
    "ndcf": "contactkit.pipeline.samples.ndcf",
    "deformable_rigid": "contactkit.pipeline.samples.deformable_rigid",
    "tactile_depth": "contactkit.pipeline.samples.tactile_depth",
    "tactile_grasp": "contactkit.pipeline.samples.tactile_grasp",
    "tacgraph": "contactkit.pipeline.samples.tacgraph",
})


@dataclass(frozen=True)
class FamilyDecl:
    """One model family, declared once.

    Args:
        name: what configs (``model.family``), checkpoints, exports and the registry call it.
        kind: the dataset kind it trains on (a name in :data:`KINDS`).
        model: the module of its plain ``nn.Module`` and typed config (``models/``).
        train: the module that registers its training side (LightningModule builder, evaluation) in
            :data:`TRAIN_FAMILIES`; empty for an estimator that is not trained (``tacgraph``).
        serve: the module that registers its serving adapter (export to ONNX, predict) in
            :data:`SERVE_FAMILIES`; empty when the family is not served yet.
        config: its model config group entry, ``configs/model/<config>.yaml``.
        thesis: the thesis chapter and section it implements.
    """

    name: str
    kind: str
    model: str
    train: str
    serve: str = ""
    config: str = ""
    thesis: str = ""


#: The model families. ``train`` and ``serve`` below are built from these rows.
FAMILIES: tuple[FamilyDecl, ...] = (
    FamilyDecl("contact_dynamics", kind="contact_dynamics", model="contactkit.models.contact_dynamics",
               train="contactkit.train.contact_dynamics", serve="contactkit.serve.family_contact_dynamics",
               config="contact_dynamics", thesis="ch. III (3.3-3.4): contact-feature dynamics, MPPI servoing"),
    FamilyDecl("ndcf", kind="ndcf", model="contactkit.models.ndcf", train="contactkit.train.ndcf",
               config="ndcf", thesis="ch. IV (4.3): neural deforming contact fields"),
    FamilyDecl("ndcf_baseline", kind="ndcf", model="contactkit.models.ndcf_baseline",
               train="contactkit.train.ndcf_baseline", config="ndcf_baseline",
               thesis="ch. IV (4.5.1): point-cloud encoder-decoder baseline"),
    FamilyDecl("deformable_rigid", kind="deformable_rigid", model="contactkit.models.deformable_rigid",
               train="contactkit.train.deformable_rigid", serve="contactkit.serve.family_deformable_rigid",
               config="deformable_rigid", thesis="ch. V (5.3): learned motion and tool contact, relaxed CQP"),
    FamilyDecl("tactile_depth", kind="tactile_depth", model="contactkit.models.tactile",
               train="contactkit.train.tactile_depth", serve="contactkit.serve.family_tactile",
               config="tactile_depth", thesis="ch. VI (6.3.1): tactile image -> depth -> tactile cloud P^T"),
    FamilyDecl("tactile_displacement", kind="tactile_grasp", model="contactkit.models.tactile",
               train="contactkit.train.tactile_grasp", serve="contactkit.serve.family_tactile",
               config="tactile_displacement", thesis="ch. VI (6.3.1): both tactile images -> in-hand displacement"),
    FamilyDecl("tactile_wrench", kind="tactile_grasp", model="contactkit.models.tactile",
               train="contactkit.train.tactile_grasp", serve="contactkit.serve.family_tactile",
               config="tactile_wrench", thesis="ch. VI (6.3.1): both tactile images -> grasp wrench, contact flag"),
    FamilyDecl("tacgraph", kind="tacgraph", model="contactkit.models.tacgraph", train="",
               serve="contactkit.serve.family_tacgraph", config="tacgraph",
               thesis="ch. VI (6.3.2-6.3.4): factor-graph in-hand pose and extrinsic contact (an estimator)"),
)

#: The training side of each family (:class:`contactkit.train.registry.Family`), by family name.
TRAIN_FAMILIES: Table = Table("model family", "name", {f.name: f.train for f in FAMILIES if f.train})

#: The serving side of each served family (:class:`contactkit.serve.families.ServeFamily`), by name.
SERVE_FAMILIES: Table = Table("serving adapter", "model family", {f.name: f.serve for f in FAMILIES if f.serve})


def family(name: str) -> FamilyDecl:
    """The declaration of family ``name``; a ContactkitError naming the known families otherwise."""
    for f in FAMILIES:
        if f.name == name:
            return f
    raise ContactkitError(f"no model family {name!r}; known: {', '.join(f.name for f in FAMILIES)}")


# --------------------------------------------------------------------------- which job writes a kind


def job_output_kinds() -> dict[str, list[str]]:
    """Dataset kind -> the jobs that write a dataset of that kind, from the job configs themselves.

    A job's output kind is the ``kind`` its stage sections declare (``pack.kind: ${samples.kind}``,
    ``pack_shear.kind: shear``), read without composing the config: nothing is required, no override
    is applied. A job with no ``kind`` in any stage section (``fem_generate``) writes raw episodes.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    kinds: dict[str, list[str]] = {}
    for job in sorted(p.stem for p in (CONFIG_DIR / "pipeline").glob("*.yaml")):
        try:
            cfg = OmegaConf.load(CONFIG_DIR / "pipeline" / f"{job}.yaml")
            declared = []
            for stage in cfg.get("stages") or []:
                kind = OmegaConf.select(cfg, f"{stage}.kind", default=None) if stage in cfg else None
                if isinstance(kind, str) and kind not in declared:
                    declared.append(kind)
        except (OSError, OmegaConfBaseException):
            continue  # an unreadable job config names no kind here; `pipeline run` reports it
        for kind in declared:
            kinds.setdefault(kind, []).append(job)
    return kinds


def job_hint_for_kind(kind: str) -> str:
    """What to run to get a dataset of ``kind``, as a clause for an error message."""
    makers = job_output_kinds().get(kind, [])
    if not makers:
        return f"no pipeline job writes kind {kind!r} (contactkit pipeline jobs lists them)"
    runs = " or ".join(f"`contactkit pipeline run {job} raw=RAW out=OUT`" for job in makers)
    return f"{runs} makes one, in OUT/datasets/{kind}"
