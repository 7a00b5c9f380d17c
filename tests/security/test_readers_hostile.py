"""Issue 26: hostile raw input never takes the platform down.

Each hostile kind of ``hostile_raw`` against the reader that meets it: the
reader raises an EpisodeError with a one-line reason naming the file, in
bounded memory (tracemalloc peaks, which count numpy's buffers too), and a
FIFO never blocks it. The last tests run the real CLI: a hostile episode is
quarantined while a good one completes.
"""

from __future__ import annotations

import json
import os
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import zarr
from helpers_raw import T0, basic_episode, basic_meta, write_basic
from hostile_raw import (
    finishes,
    big_csv,
    fifo_in_episode,
    lying_cloud_header,
    lying_image_header,
    lying_ply_count,
    press_episode,
    symlink_out_of_episode,
    vtk_cells_bomb,
    yaml_bomb,
)

from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.ingest import ingest_episode, raw_inputs, resolve_config
from contactkit.pipeline.sources import McapLog, load_episode_meta, read_frame_times, read_scan
from contactkit.pipeline.sources.limits import DEFAULT_BUDGET, ReadBudget, check_regular, load_yaml
from contactkit.sim.fem_mesh import read_vtk
from contactkit.sim.raw_writer import RawEpisodeWriter

MB = 1 << 20


def _peak(fn):
    """(the exception fn raised or None, peak traced bytes while it ran)."""
    tracemalloc.start()
    try:
        fn()
        err = None
    except Exception as exc:  # noqa: BLE001 - the tests inspect it
        err = exc
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return err, peak


def _refused(fn, match: str, max_mb: float = 32.0) -> EpisodeError:
    err, peak = _peak(fn)
    assert isinstance(err, EpisodeError), f"expected EpisodeError, got {err!r}"
    text = str(err)
    assert "\n" not in text and match in text, text
    assert peak < max_mb * MB, f"peak {peak / MB:.0f} MiB while refusing: {text}"
    return err


def _ingest(ep: Path, tmp: Path, config: dict | None = None):
    dest = tmp / f"out_{ep.name}_{len(list(tmp.glob('out_*')))}"
    return lambda: ingest_episode(ep, dest, config or {})



def _finishes(fn, timeout: float = 120.0):
    return finishes(fn, timeout)


# --------------------------------------------------------------------------- YAML


def test_yaml_bomb_is_refused_before_expansion(tmp_path):
    ep = basic_episode(tmp_path / "raw")
    path = yaml_bomb(ep)
    assert path.stat().st_size < 4096  # the 2 KB attack of the issue
    _refused(lambda: load_episode_meta(ep), "episode.yaml: YAML anchors and aliases are not allowed", 8)
    _refused(_ingest(ep, tmp_path), "anchors and aliases", 8)


def test_one_yaml_loader_everywhere(tmp_path, capsys):
    assert load_yaml("a: [1, 2]\nb: {c: x}", "t") == {"a": [1, 2], "b": {"c": "x"}}
    with pytest.raises(EpisodeError, match="t: YAML anchors and aliases"):
        load_yaml("a: &x [1]\nb: *x", "t")
    with pytest.raises(EpisodeError, match="nested deeper than 64"):
        load_yaml("[" * 200 + "]" * 200, "t")
    with pytest.raises(EpisodeError, match="more than 10 YAML nodes"):
        load_yaml(str(list(range(20))), "t", ReadBudget(max_yaml_nodes=10))
    with pytest.raises(EpisodeError, match="t: 2.0 KiB of YAML is over the read budget's 1.0 KiB"):
        load_yaml("x" * 2000, "t", ReadBudget(max_yaml_kb=1))
    # rosbag2 metadata.yaml goes through it
    w = RawEpisodeWriter(tmp_path / "bag", "ep_000000", basic_meta(), log_format="rosbag2", split_bytes=500)
    write_basic(w, 10)
    ep = w.close()
    meta = ep / "log" / "metadata.yaml"
    meta.write_text(meta.read_text() + "extra: &e [1, 2]\nmore: *e\n")
    _refused(lambda: McapLog(ep), "log/metadata.yaml: YAML anchors and aliases", 8)
    # ... and label contact-line's --set values (exit 2, one line, no traceback)
    from contactkit.cli.label import contact_line_main

    w = RawEpisodeWriter(tmp_path / "scan", "ep_000000", basic_meta())
    scan = w.scan(T0, np.random.default_rng(0).uniform(0, 0.3, (300, 3)))
    w.close()
    assert contact_line_main([str(scan), "--set", "band_max=*boom"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("contactkit: error: --set band_max: YAML anchors and aliases") and "\n" not in err


# --------------------------------------------------------------------------- VTK


def test_vtk_cells_bomb(tmp_path):
    ep = press_episode(tmp_path / "raw")
    ingest_episode(ep, tmp_path / "good", {})  # the press is fine before the attack
    path = vtk_cells_bomb(ep)
    _refused(_ingest(ep, tmp_path), "fem/sponge_nominal.vtk: 1000000000000 cells are over the read budget", 16)
    # a count within the budget is checked against the values actually present
    vtk_cells_bomb(ep, declared=1000)
    _refused(lambda: read_vtk(path, root=ep), "CELLS declares 1000 cells in 1 values", 16)
    text = path.read_text().replace("CELLS 1000 1\n-1\n", "CELLS 1 1\n-1\n")
    path.write_text(text)
    _refused(lambda: read_vtk(path, root=ep), "cell 0 has -1 vertices", 16)
    path.write_text(text.replace("CELLS 1 1\n-1\n", "CELLS 1 5\n9 0 1 2 3\n"))
    _refused(lambda: read_vtk(path, root=ep), "cell 0 runs past the 5 values", 16)


def test_vtk_budget_is_configurable_through_ingest(tmp_path):
    ep = press_episode(tmp_path / "raw")
    # the 2-cell cube has 27 points and 48 tets; a budget of 20 cells refuses it
    _refused(_ingest(ep, tmp_path, {"budget": {"max_cells": 20}}), "over the read budget's 20 (max_cells)", 16)


# --------------------------------------------------------------------------- GelSight CSV


@pytest.mark.slow  # 1 M rows parsed under tracemalloc: 15-50 s here; the 6 MB case below stays in the default run
def test_big_csv_stops_at_the_row_cap_in_bounded_memory(tmp_path):
    ep = basic_episode(tmp_path / "raw")
    path = big_csv(ep, mb=46)
    assert path.stat().st_size > 45e6
    # the old reader took ~740 MB for this file; the cap stops at 1 M rows (8 MB of int64)
    _refused(lambda: read_frame_times(path, "gelsight/left.csv", root=ep),
             "gelsight/left.csv: more than 1000000 rows", 24)


def test_csv_memory_is_proportional_to_its_rows(tmp_path):
    ep = basic_episode(tmp_path / "raw")
    path = big_csv(ep, mb=2)
    rows = sum(1 for _ in open(path)) - 1
    box = {}
    err, peak = _peak(lambda: box.setdefault("t", read_frame_times(path, root=ep)))
    assert err is None and len(box["t"]) == rows
    np.testing.assert_array_equal(box["t"][:3] - box["t"][0], [0, 40_000_000, 80_000_000])
    # int64 rows, the growing buffer and its final copy: well under 4 x 8 bytes a row
    assert peak < 4 * 8 * rows + MB, f"{peak / MB:.1f} MiB for {rows} rows"
    # the cap comes from the budget
    _refused(lambda: read_frame_times(path, root=ep, budget=ReadBudget(max_csv_rows=rows - 1)),
             f"more than {rows - 1} rows", 8)
    path.write_text("frame,t_ns\n0," + "9" * 300 + "\n")
    _refused(lambda: read_frame_times(path, root=ep), "row 2 is longer than 256 characters", 8)


# --------------------------------------------------------------------------- special files


@pytest.mark.parametrize("rel", ["scans/1700000000000000000.ply", "gelsight/left.mp4", "gelsight/left.csv",
                                 "episode.yaml", "log.mcap"])
def test_fifo_is_refused_without_blocking(tmp_path, rel):
    ep = basic_episode(tmp_path / "raw")
    if rel.startswith("gelsight"):
        big_csv(ep, mb=0.001)  # writes a tiny left.mp4 and a valid left.csv first
    fifo = fifo_in_episode(ep, rel)
    assert fifo.is_fifo()
    assert fifo not in raw_inputs(ep)  # the driver never hashes (opens) it
    box = _finishes(_ingest(ep, tmp_path))
    err = box.get("error")
    assert isinstance(err, EpisodeError), repr(err)
    assert str(err) == f"{rel}: is a FIFO, not a regular file; refusing to read it"


def test_fifo_in_a_fem_press_is_refused(tmp_path):
    ep = press_episode(tmp_path / "raw")
    fifo_in_episode(ep, "fem/terrain.vtk")
    err = _finishes(_ingest(ep, tmp_path)).get("error")
    assert isinstance(err, EpisodeError) and "fem/terrain.vtk: is a FIFO" in str(err)


@pytest.mark.parametrize("rel", ["episode.yaml", "log.mcap", "scans/1700000000000000000.ply"])
def test_symlink_out_of_episode_is_refused(tmp_path, rel):
    w = RawEpisodeWriter(tmp_path / "raw", "ep_000000", basic_meta())
    write_basic(w, 10)
    w.scan(T0, np.random.default_rng(0).uniform(0, 0.3, (300, 3)))
    ep = w.close()
    ingest_episode(ep, tmp_path / "good", {})  # fine before the attack
    link = symlink_out_of_episode(ep, rel)
    assert link.is_symlink() and link.resolve().is_file()  # the target is a valid file: only its place is wrong
    assert link not in raw_inputs(ep)
    _refused(_ingest(ep, tmp_path), f"{rel}: a symlink leads outside the episode directory", 16)


def test_links_inside_the_episode_and_devices(tmp_path):
    w = RawEpisodeWriter(tmp_path / "raw", "ep_000000", basic_meta())
    write_basic(w, 10)
    scan = w.scan(T0, np.random.default_rng(0).uniform(0, 0.3, (300, 3)))
    ep = w.close()
    # a link that stays inside the episode is fine
    (ep / "truth").mkdir()
    os.replace(scan, ep / "truth" / "scan.ply")
    os.symlink("../truth/scan.ply", scan)
    assert ingest_episode(ep, tmp_path / "a", {})["streams"]["scans"] == 1
    # a device: refused by its type (here given without a root, as the CLI does)
    with pytest.raises(EpisodeError, match="/dev/zero: is a character device"):
        check_regular(Path("/dev/zero"))
    with pytest.raises(EpisodeError, match="x.ply: is a character device"):
        read_scan(Path("/dev/zero"), "mm", label="x.ply")
    # a rosbag2 metadata.yaml cannot name a split outside the bag either
    w = RawEpisodeWriter(tmp_path / "bag", "ep_000000", basic_meta(), log_format="rosbag2")
    write_basic(w, 10)
    ep = w.close()
    meta = ep / "log" / "metadata.yaml"
    meta.write_text(meta.read_text().replace("- log_0.mcap", f"- {'../' * 12}etc/hostname", 1))
    _refused(lambda: McapLog(ep), "a symlink leads outside the episode directory", 8)


# --------------------------------------------------------------------------- MCAP message headers


@pytest.mark.parametrize("lie, match", [
    ({}, "declares 1073741824x4 points, over the read budget's 20000000 (max_points)"),
    ({"height": 1000, "row_step": 0}, "row_step 0 is less than width 4 x point_step 12"),
    ({"height": 1, "width": 1000, "row_step": 12000}, "declares 1x1000 points needing 12000 bytes but its data has 48"),
    ({"height": 1, "point_step": 0}, "point_step 0 does not hold its x, y, z fields"),
])
def test_lying_cloud_header(tmp_path, lie, match):
    ep = basic_episode(tmp_path / "raw")
    lying_cloud_header(ep, **lie)
    _refused(_ingest(ep, tmp_path), f"log.mcap: /camera/scene/points: PointCloud2 {match}", 16)


@pytest.mark.parametrize("compressed, match", [
    (False, "/camera/scene/image: Image declares 65536x65536 pixels, over the read budget's 50000000"),
    (True, "/camera/scene/image/compressed: CompressedImage declares 30000x30000 pixels, over the read budget"),
])
def test_lying_image_header(tmp_path, compressed, match):
    ep = basic_episode(tmp_path / "raw")
    lying_image_header(ep, compressed=compressed)
    _refused(_ingest(ep, tmp_path), f"log.mcap: {match}", 16)


def test_lying_mcap_record_length(tmp_path):
    """A record whose declared length runs past the end of the file is refused before it is read."""
    ep = basic_episode(tmp_path / "raw", n=200)
    data = bytearray((ep / "log.mcap").read_bytes())
    # the first record after the 8-byte magic is the Header: opcode, then its uint64 length
    data[9:17] = (1 << 31).to_bytes(8, "little")  # under mcap's own 4 GiB limit
    (ep / "log.mcap").write_bytes(bytes(data))
    _refused(lambda: list(McapLog(ep).iter_messages()), "log.mcap: unreadable or truncated MCAP (a record declares 21474835", 8)


# --------------------------------------------------------------------------- PLY


@pytest.mark.parametrize("binary", [False, True])
def test_lying_ply_count(tmp_path, binary):
    ep = basic_episode(tmp_path / "raw")
    path = lying_ply_count(ep, binary=binary)
    # over max_points: refused from the header (the old reader asked numpy for 11 GiB)
    _refused(_ingest(ep, tmp_path), f"scans/{path.name}: PLY declares 1000000000 vertices, over the read budget", 8)
    # within the budget but more than the bytes present
    lying_ply_count(ep, declared=1_000_000, binary=binary)
    _refused(lambda: read_scan(path, "mm", root=ep), "its header declares element vertex 1000000, needing at least", 8)


def test_budget_defaults_and_config():
    b = DEFAULT_BUDGET
    assert b.max_points >= 4 * 5_000_000  # several Photoneo scans' worth
    assert b.max_csv_rows >= 3600 * 60 and b.max_cell_size >= 3 and b.max_image_pixels >= 4096 * 3072
    cfg = resolve_config({"budget": {"max_points": 1000}})
    assert cfg["budget"] == {"max_points": 1000}
    assert resolve_config({})["budget"] == {}
    with pytest.raises(ContactkitError, match="unknown keys \\['max_pointz'\\]"):
        resolve_config({"budget": {"max_pointz": 1}})
    with pytest.raises(ContactkitError, match="max_points must be a positive integer"):
        resolve_config({"budget": {"max_points": -1}})


def test_scan_budget_reaches_the_reader_through_ingest_config(tmp_path):
    w = RawEpisodeWriter(tmp_path / "raw", "ep_000000", basic_meta())
    write_basic(w, 10)
    w.scan(T0, np.random.default_rng(0).uniform(0, 0.3, (300, 3)))
    ep = w.close()
    assert ingest_episode(ep, tmp_path / "a", {})["streams"]["scans"] == 1
    _refused(_ingest(ep, tmp_path, {"budget": {"max_points": 299}}), "over the read budget's 299 (max_points)", 8)


# --------------------------------------------------------------------------- through the CLI


def test_cli_quarantines_hostile_episodes_and_completes_the_good_one(tmp_path, capsys):
    from contactkit.cli import main

    raw, out = tmp_path / "raw", tmp_path / "out"
    basic_episode(raw, "good_0", n=40)
    yaml_bomb(basic_episode(raw, "bomb_1"))
    fifo_in_episode(basic_episode(raw, "fifo_2"))
    lying_cloud_header(basic_episode(raw, "cloud_3"))
    box = _finishes(lambda: main(["pipeline", "run", "ingest", f"raw={raw}", f"out={out}", "workers=0"]), 300)
    assert "error" not in box, repr(box.get("error"))
    printed = capsys.readouterr().out
    assert "3 quarantined" in printed
    errors = {json.loads(line)["episode"]: json.loads(line) for line in (out / "errors.jsonl").read_text().splitlines()}
    assert set(errors) == {"bomb_1", "fifo_2", "cloud_3"}
    assert all(e["stage"] == "ingest" and "\n" not in e["reason"] for e in errors.values())
    assert "anchors and aliases" in errors["bomb_1"]["reason"]
    assert "is a FIFO" in errors["fifo_2"]["reason"]
    assert "max_points" in errors["cloud_3"]["reason"]
    store = zarr.open_group(out / "episodes.zarr", mode="r")
    assert sorted(store.group_keys()) == ["good_0"]
    assert store["good_0/wrench/data"].shape == (40, 6)
    # the budget reaches the readers through the job config
    out2 = tmp_path / "out2"
    main(["pipeline", "run", "ingest", f"raw={raw}", f"out={out2}", "workers=0", "+ingest.budget.max_yaml_kb=0.5"])
    reason = {json.loads(line)["episode"]: json.loads(line)["reason"]
              for line in (out2 / "errors.jsonl").read_text().splitlines()}["good_0"]
    assert reason.startswith("episode.yaml: ") and reason.endswith("over the read budget's 512 B (max_yaml_kb)")
    capsys.readouterr()
    assert main(["pipeline", "status", str(out)]) == 0
    status = capsys.readouterr().out.splitlines()
    ingest_row = next(line.split() for line in status if line.split()[:1] == ["ingest"])
    assert ingest_row[1:] == ["1", "3", "0"]  # done, failed, pending
