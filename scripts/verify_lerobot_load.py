"""Load a contactkit LeRobot export back with lerobot (run inside the lerobot venv, not ours).

Usage: python scripts/verify_lerobot_load.py LEROBOT_ROOT
Prints what lerobot sees and exits non-zero if anything does not match the export.
"""

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # local files only, never the hub

import lerobot  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

root = Path(sys.argv[1])
info = json.loads((root / "meta" / "info.json").read_text())
ds = LeRobotDataset("contactkit/shear", root=root, video_backend="pyav")
print(f"lerobot {lerobot.__version__}: codebase {ds.meta.info['codebase_version']}, "
      f"{ds.num_episodes} episodes, {ds.num_frames} frames, fps {ds.fps}")
assert ds.num_episodes == info["total_episodes"] and ds.num_frames == info["total_frames"]
for i in (0, len(ds) - 1):
    item = ds[i]
    shapes = {k: tuple(v.shape) for k, v in item.items() if hasattr(v, "shape")}
    print(f"frame {i}: task={item['task']!r}")
    for k in sorted(shapes):
        print(f"  {k}: {shapes[k]}")
    for key, ft in info["features"].items():
        if ft["dtype"] == "video":
            h, w, c = ft["shape"]
            assert shapes[key] == (c, h, w), (key, shapes[key])
            assert 0.0 <= float(item[key].min()) and float(item[key].max()) <= 1.0
    assert shapes["observation.state"] == (info["features"]["observation.state"]["shape"][0],)
    assert shapes["action"] == (info["features"]["action"]["shape"][0],)
print("stats keys:", sorted(ds.meta.stats))
print("OK: lerobot loaded the export")
