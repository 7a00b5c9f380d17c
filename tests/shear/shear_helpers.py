"""Small GelSight episodes for the shear tests in this folder (written by the simulator, read by the pipeline)."""

from __future__ import annotations

import shutil
from pathlib import Path

from contactkit.sim.gelsight import GelsightSceneConfig, generate_gelsight_episodes

#: short episodes with the full timeline (grasp, set down, release, re-grasp)
SHORT = GelsightSceneConfig(duration_s=1.6)


def make_raw(root: Path, episodes: int = 2, seed: int = 0, duration_s: float = 1.6) -> list[Path]:
    return generate_gelsight_episodes(root, episodes=episodes, seed=seed,
                                      config=GelsightSceneConfig(duration_s=duration_s))


def truncate_video(episode_dir: Path, side: str = "left", keep: float = 0.5) -> None:
    """Cut gelsight/<side>.mp4 to a fraction of its bytes (a recorder that died mid-file)."""
    path = Path(episode_dir) / "gelsight" / f"{side}.mp4"
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def drop_csv_row(episode_dir: Path, side: str = "right") -> None:
    """Remove the last row of gelsight/<side>.csv (its length no longer matches the video)."""
    path = Path(episode_dir) / "gelsight" / f"{side}.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n")


def copy_episode(src: Path, root: Path, new_id: str) -> Path:
    """Copy a raw episode under a new id (episode.yaml's episode_id rewritten)."""
    import yaml

    dst = Path(root) / new_id
    shutil.copytree(src, dst)
    doc = yaml.safe_load((dst / "episode.yaml").read_text())
    doc["episode_id"] = new_id
    (dst / "episode.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return dst
