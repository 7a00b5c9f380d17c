"""Smoke tests of the ingest benchmark and the benchmark runner (benchmarks/).

The benchmark runs end to end on a tiny dataset (Ray included), so a broken
measurement is found here rather than in `make bench`; the runner's doc
rewriting is checked on real files. Nothing here asserts a speed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

# `benchmarks` is a top-level package of the checkout, not of the installed
# contactkit, and dash (a dependency of open3d) installs an unrelated top-level
# `benchmarks` package in site-packages: put the checkout first and drop any
# other `benchmarks` already imported.
REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
_other = sys.modules.get("benchmarks")
if _other is not None and Path(getattr(_other, "__file__", "") or "").parent != REPO / "benchmarks":
    for _name in [n for n in sys.modules if n == "benchmarks" or n.startswith("benchmarks.")]:
        del sys.modules[_name]

from benchmarks import bench_ingest, run as bench_run  # noqa: E402
from contactkit.errors import ContactkitError  # noqa: E402

TINY = bench_ingest.DataSpec(episodes=2, duration_s=0.2, image_size=(64, 48), cloud_points=256)


def test_write_dataset_counts_match_the_logs(tmp_path):
    import zarr

    from contactkit.pipeline.ingest import ingest_episode

    written = bench_ingest.write_dataset(tmp_path / "raw", TINY)
    assert sorted(written) == ["ep_000000", "ep_000001"]
    counts = written["ep_000000"]
    assert counts == {"wrench": 100, "ee_pose": 20, "camera_scene_image": 6, "camera_wrist_points": 3}
    # the bare decoder sees exactly the messages written
    n, nbytes = bench_ingest.decode_logs([str(tmp_path / "raw" / ep / "log.mcap") for ep in written])
    assert n == sum(sum(c.values()) for c in written.values())
    assert nbytes > 6 * 64 * 48 * 3  # the images alone
    # and ingest stores them all, images as written
    info = ingest_episode(tmp_path / "raw" / "ep_000000", tmp_path / "ep.zarr", {})
    assert info["streams"] == counts
    img = zarr.open_group(tmp_path / "ep.zarr", mode="r")["camera_scene_image"]["data"]
    assert img.shape == (6, 48, 64, 3) and int(img[:].max()) > 0


@pytest.mark.parametrize("ray", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_measure_tiny_gives_consistent_rows(tmp_path, ray):
    # With Ray it takes 15-40 s here (ray.init alone 8-20 s on 2 loaded cores): slow.
    res = bench_ingest.measure(tmp_path, TINY, repeats=1, ray=ray)
    bench_run.check_result("ingest", res)
    rows = {r["run"]: r for r in res["table"]}
    # ingest with 1 worker beside decode with 1 process, 2 beside 2, Ray last
    assert list(rows)[:4] == ["bare decode, 1 process", "ingest, executor=local workers=1",
                              "bare decode, 2 processes", "ingest, executor=local workers=2"]
    assert any("executor=ray" in r for r in rows) == ray
    for r in res["table"]:
        assert r["s"] > 0 and r["MB/s"] > 0
        assert (r["msg/s"] is None) != (r["episodes/s"] is None)
    for n, decode in ((1, "bare decode, 1 process"), (2, "bare decode, 2 processes")):
        local = rows[f"ingest, executor=local workers={n}"]
        assert local["baseline"] == decode
        assert local["vs decode"] == pytest.approx(local["MB/s"] / rows[decode]["MB/s"], abs=0.01)
    f = res["figures"]
    assert f["local_eps"] == rows["ingest, executor=local workers=2"]["episodes/s"]
    assert f["local1_vs_decode_1p"] == rows["ingest, executor=local workers=1"]["vs decode"]
    assert "Baseline" in res["notes"]
    if ray:
        ray_row = next(r for name, r in rows.items() if "executor=ray" in name)
        local = rows["ingest, executor=local workers=2"]
        assert ray_row["vs local"] == pytest.approx(ray_row["MB/s"] / local["MB/s"], abs=0.01)
        assert f["ray_init_s"] > 0 and f["ray_first_job_s"] > 0 and "ray.init" in res["notes"]


def test_update_doc_rewrites_only_its_section(tmp_path):
    doc = tmp_path / "benchmarks.md"
    info = bench_run.machine_info()
    assert info["cores"] >= 1 and info["cpu"]
    timing = {"seconds": 1.0, "load_before": 0.5, "load_after": 0.7}
    result = {"table": [{"run": "a", "MB/s": 1.25}, {"run": "b|c", "x": 3}], "notes": "the protocol",
              "figures": {"a_MBps": 1.25}}

    def section(name, notes):
        return bench_run.render_section(name, f"Title {name}", {**result, "notes": notes}, quick=True,
                                        command="python -m benchmarks.run --quick", info=info, timing=timing)

    bench_run.update_doc(doc, "one", section("one", "first notes"))
    assert doc.read_text().startswith("# Benchmarks")
    bench_run.update_doc(doc, "two", section("two", "second notes"))
    text = doc.read_text()
    assert text.index("<!-- bench:one:start -->") < text.index("<!-- bench:two:start -->")
    assert "| run | MB/s | x |" in text and "| b\\|c |  | 3 |" in text  # union of columns, pipes escaped
    assert info["cpu"] in text and "--quick" in text

    # Someone edits text outside the markers; re-running "one" keeps it and "two" intact.
    doc.write_text(text.replace("# Benchmarks\n", "# Benchmarks\n\nHand-written intro.\n"))
    bench_run.update_doc(doc, "one", section("one", "new notes"))
    text2 = doc.read_text()
    assert "Hand-written intro." in text2 and "new notes" in text2 and "first notes" not in text2
    two = text2[text2.index("<!-- bench:two:start -->"):text2.index("<!-- bench:two:end -->")]
    assert "second notes" in two and text2.count("<!-- bench:one:start -->") == 1

    doc.write_text("<!-- bench:one:end -->\n<!-- bench:one:start -->\n")
    with pytest.raises(ContactkitError, match="unpaired or out of order"):
        bench_run.update_doc(doc, "one", section("one", "x"))


def test_check_result_names_the_problem():
    with pytest.raises(ContactkitError, match="figures"):
        bench_run.check_result("x", {"table": [], "notes": "", "figures": {"a": "fast"}})
    with pytest.raises(ContactkitError, match="table"):
        bench_run.check_result("x", {"table": {}, "notes": "", "figures": {}})


def test_runner_discovers_and_lists(capsys, tmp_path):
    benches = bench_run.discover()
    assert benches["ingest"] is bench_ingest
    assert bench_run.main(["--list"]) == 0
    assert "ingest:" in capsys.readouterr().out
    assert bench_run.main(["--only", "nosuch", "--no-doc", "--workdir", str(tmp_path)]) == 2
    assert "unknown benchmark nosuch" in capsys.readouterr().err


@pytest.mark.slow
def test_runner_quick_ingest_writes_doc_and_json(tmp_path):
    doc = tmp_path / "benchmarks.md"
    code = bench_run.main(["--quick", "--only", "ingest", "--doc", str(doc), "--workdir", str(tmp_path / "w")])
    assert code == 0
    text = doc.read_text()
    assert "<!-- bench:ingest:start -->" in text and "executor=ray" in text
    saved = json.loads((tmp_path / "w" / "ingest.json").read_text())
    assert saved["figures"]["local_MBps"] > 0 and not (tmp_path / "w" / "ingest").exists()


def test_rows_keep_small_rates_positive():
    # 40 kB in 1 s on a loaded machine: a fixed one-decimal rounding reported 0.0 MB/s (a flaky failure).
    r = bench_ingest._row("local", "x", [1.0], 40_000, "episodes/s", 1)
    assert r["MB/s"] == 0.04 and r["episodes/s"] == 1.0 and r["s"] == 1.0
    assert bench_ingest._row("big", "x", [2.0], 1_234_567_890, "msg/s", 10_000)["MB/s"] == 617.0
