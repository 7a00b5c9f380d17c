"""A fit opens its dataset once (``contactkit.datasets.handle.open_dataset``) and hands the handle to the
family and the data modules; the in-contact contact-line statistics the contact_dynamics family
normalises with are computed at pack time into ``stats.json``, identical to the pass a fit made before,
and a dataset packed before (no such statistics) still trains, to the same weights."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import torch
from cd_data import TINY

from contactkit.cli import main as cli
from contactkit.datasets.handle import open_dataset
from contactkit.train.contact_dynamics import contact_line_stats

#: Paths whose opens the audit hook counts, while a test sets them (audit hooks stay for the process).
_WATCH: dict[str, int] = {}


def _audit(event: str, args) -> None:
    if event == "open" and _WATCH and isinstance(args[0], (str, bytes)):
        path = args[0].decode() if isinstance(args[0], bytes) else args[0]
        if path in _WATCH:
            _WATCH[path] += 1


sys.addaudithook(_audit)


def test_pack_writes_the_in_contact_line_stats_a_fit_computed(dataset):
    stats = json.loads((dataset / "stats.json").read_text())
    packed = stats["masked"]["line"]
    assert packed["mask"] == "contact" and packed["count"] > 2
    assert list(stats) == ["schema_version", "kind", "kind_version", "split", "fields", "masked"]
    on_the_fly = contact_line_stats(dataset)  # the pass over the train split every fit made
    assert packed["mean"] == on_the_fly["mean"] and packed["std"] == on_the_fly["std"]  # exactly


def _fit(data: Path, run_dir: Path, capsys) -> tuple[dict, str]:
    assert cli(["train", "fit", f"data={data}", f"run_dir={run_dir}", *TINY]) == 0
    out = capsys.readouterr().out
    ckpt = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True)
    return ckpt, out


def test_a_fit_reads_manifest_and_stats_once_and_an_old_dataset_trains_to_the_same_weights(
        dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    files = [str(dataset / "manifest.json"), str(dataset / "stats.json")]
    _WATCH.update({f: 0 for f in files})
    try:
        new, out = _fit(dataset, tmp_path / "new", capsys)
        counts = dict(_WATCH)
    finally:
        _WATCH.clear()
    assert counts == {f: 1 for f in files}, counts  # fit, family, data module and the eval after it
    assert "no in-contact line statistics" not in out
    assert new["data"]["dir"] == str(dataset) and new["data"]["manifest_hash"] == open_dataset(dataset).manifest_hash

    # The same dataset as packed before stats.json had its masked section.
    old_data = tmp_path / "old" / "contact_dynamics"
    shutil.copytree(dataset, old_data)
    stats = json.loads((old_data / "stats.json").read_text())
    del stats["masked"]
    (old_data / "stats.json").write_text(json.dumps(stats, indent=2) + "\n")
    old, out = _fit(old_data, tmp_path / "old_run", capsys)
    lines = [ln for ln in out.splitlines() if "no in-contact line statistics" in ln]
    assert len(lines) == 1 and "computing them from the train split" in lines[0]
    assert new["state_dict"].keys() == old["state_dict"].keys()
    for name, value in new["state_dict"].items():
        assert torch.equal(value, old["state_dict"][name]), name  # bit-identical weights and buffers
    assert new["stats"]["fields"] == old["stats"]["fields"]


def test_open_dataset_errors_are_one_line(tmp_path):
    from contactkit.errors import ContactkitError

    with pytest.raises(ContactkitError, match="no manifest.json"):
        open_dataset(tmp_path)
