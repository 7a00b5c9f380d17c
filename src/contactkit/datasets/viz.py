"""Pictures of one sample of a dataset, one renderer per kind (``contactkit datasets viz``), and of one labelled scan.

Static PNGs for the docs and for a quick look without a viewer
(``contactkit datasets view`` is the interactive counterpart). Each kind
has one renderer in :data:`RENDERERS` (filled by :func:`renderer`):

- ``shear`` (thesis Fig. 7.2): the top row holds the step's annotated camera
  views side by side, the bottom row each GelSight frame with its pooled
  shear drawn as arrows from the cell centres (colour graded on the same
  scale as the views: 0 .. clip x p95);
- ``ft_pose``: the episode's end-effector path with the step's pose (axes)
  and force, beside the episode's wrench with the step marked;
- ``contact_dynamics``: the window's first cloud in E_t with its contact
  line label, beside that step's wrench;
- ``ndcf``: the deformed mesh with its contact faces, the contact patch seen
  from below, and the partial cloud coloured by camera;
- ``tactile_depth``: reference and tactile frame, depth label and contact mask;
- ``tactile_grasp``: both sensors' frames and references, the δ and wrench labels;
- ``tacgraph``: the poke episode in W (environment, gripper path, visual cloud,
  Eq. 6.12 contacts and forces), the wrench over the frames, the frames at contact.

:func:`plot_contact_line` draws a scan, its table plane and the contact line
the labeler found (``contactkit label contact-line --png``).

Reads the shards directly (tar members), so it needs nothing but the
dataset directory; the matplotlib pictures use the headless Agg canvas.
"""

from __future__ import annotations

import tarfile
from pathlib import Path
from typing import Callable

import numpy as np

from contactkit.datasets.shards import decode_member, read_manifest, read_manifest_entry, sample_key
from contactkit.errors import ContactkitError, require
from contactkit.registry import Table

__all__ = ["read_sample", "render_step", "compose_step", "RENDERERS", "renderer", "plot_contact_line"]

#: ``fn(dataset_dir, manifest, episode_id, step, out_png)`` per kind: write the PNG of one sample.
RenderFn = Callable[[Path, dict, str, int, Path], None]
RENDERERS: Table[RenderFn] = Table("picture", "dataset kind")
renderer = RENDERERS.register  # @renderer("kind") registers the PNG renderer of a dataset kind


def read_sample(dataset_dir: Path, episode_id: str, step: int) -> tuple[dict[str, np.ndarray], str]:
    """The decoded fields of sample ``<episode_id>__<step>`` and the split it is in."""
    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir)
    key = sample_key(episode_id, int(step))
    for split, info in manifest["splits"].items():
        for shard in info["shards"]:
            fields: dict[str, np.ndarray] = {}
            with tarfile.open(dataset_dir / "shards" / split / shard["name"]) as tar:
                for member in tar:
                    name = member.name
                    if not name.startswith(key + "."):
                        if fields:
                            break  # a sample's members are adjacent
                        continue
                    _, field, enc = name.split(".")
                    fields[field] = decode_member(enc, tar.extractfile(member).read())
            if fields:
                return fields, split
    raise ContactkitError(f"{dataset_dir}: no sample {key} (episode {episode_id!r}, step {step}) in any split")


def _fit_height(img: np.ndarray, h: int) -> np.ndarray:
    import cv2

    if img.shape[0] == h:
        return img
    w = int(round(img.shape[1] * h / img.shape[0]))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    img = img.copy()
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def compose_step(sample: dict[str, np.ndarray], p95_px: float, clip_factor: float = 2.0,
                 height: int = 240) -> np.ndarray:
    """(H, W, 3) uint8 RGB picture of one ``shear`` sample (views on top, tactile frames below)."""
    from contactkit.datasets.draw import draw_tactile_arrows

    views = [_label(_fit_height(sample[k], height), k.removeprefix("image_"))
             for k in sorted(sample) if k.startswith("image_")]
    vmax = clip_factor * p95_px
    # Arrows on the raw frame: a p95 shear draws as long as half a pooling cell.
    tact = []
    for side in ("left", "right"):
        frame, shear = sample.get(f"tactile_{side}"), sample.get(f"shear_{side}")
        if frame is None or shear is None:
            continue
        gain = 0.5 * frame.shape[1] / shear.shape[1] / max(p95_px, 1e-6)
        tact.append(_label(_fit_height(draw_tactile_arrows(frame, shear, gain=gain, vmax_px=vmax), height),
                           f"tactile {side}"))
    rows = [np.concatenate(r, axis=1) for r in (views, tact) if r]
    if not rows:
        raise ContactkitError("sample has no image_* or tactile_* fields to draw")
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return np.concatenate(rows, axis=0)


@renderer("shear")
def render_shear(dataset_dir: Path, manifest: dict, episode_id: str, step: int, out_png: Path) -> None:
    """Annotated views on top, tactile frames with shear arrows below (cv2)."""
    import cv2

    sample, _ = read_sample(dataset_dir, episode_id, step)
    sec = manifest.get("shear") or {}
    task = (sec.get("episodes") or {}).get(episode_id, {}).get("task")
    p95 = (sec.get("p95_px") or {}).get(task)
    if p95 is None:
        mags = [np.linalg.norm(sample[f"shear_{s}"], axis=-1) for s in ("left", "right") if f"shear_{s}" in sample]
        p95 = float(np.percentile(np.concatenate([m.ravel() for m in mags]), 95)) if mags else 1.0
    img = compose_step(sample, max(float(p95), 1e-3), float(sec.get("clip_factor", 2.0)))
    if not cv2.imwrite(str(out_png), np.ascontiguousarray(img[..., ::-1])):
        raise ContactkitError(f"{out_png}: could not write the PNG")


# --------------------------------------------------------------------------- matplotlib pictures


def _figure(width: float, height: float):
    """A matplotlib Figure on the headless Agg canvas (no pyplot, no global backend)."""
    require("matplotlib", "train")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, out_png: Path) -> None:
    try:
        fig.savefig(out_png, format="png")
    except OSError as exc:
        raise ContactkitError(f"{out_png}: could not write the PNG ({exc.strerror or exc})") from None


def _subsample(points: np.ndarray, n: int) -> np.ndarray:
    """At most n points, evenly strided (deterministic)."""
    points = np.asarray(points)
    if len(points) <= n:
        return np.arange(len(points))
    return np.linspace(0, len(points) - 1, n).astype(np.int64)


def _equal_3d(ax, points: np.ndarray) -> None:
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        return
    lo, hi = pts.min(0), pts.max(0)
    c, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))


def _axes_triad(ax, X: np.ndarray, length: float) -> None:
    for i, color in enumerate(("tab:red", "tab:green", "tab:blue")):
        o, d = X[:3, 3], X[:3, i] * length
        ax.plot([o[0], o[0] + d[0]], [o[1], o[1] + d[1]], [o[2], o[2] + d[2]], color=color, lw=2)


def _index_of(steps: list[int], step: int, episode_id: str, dataset_dir: Path) -> int:
    if step not in steps:
        raise ContactkitError(f"{dataset_dir}: episode {episode_id!r} has no step {step}; steps 0..{len(steps) - 1}")
    return steps.index(step)


@renderer("ft_pose")
def render_ft_pose(dataset_dir: Path, manifest: dict, episode_id: str, step: int, out_png: Path) -> None:
    """The episode's path with the step's pose and force; the episode's wrench with the step marked."""
    from contactkit.datasets.view import WRENCH_NAMES, read_episode

    ep = read_episode(dataset_dir, episode_id)
    k = _index_of(ep.steps, step, episode_id, dataset_dir)
    X = np.stack([s["X_WE"] for s in ep.samples])
    w = np.stack([s["wrench"] for s in ep.samples]).astype(np.float64)
    t = (np.array([int(s["t_ns"]) for s in ep.samples]) - int(ep.samples[0]["t_ns"])) / 1e9
    fig = _figure(10, 4.2)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    p = X[:, :3, 3]
    ax.plot(p[:, 0], p[:, 1], p[:, 2], color="tab:gray", lw=1)
    span = max(float(np.ptp(p, axis=0).max()), 0.05)
    _axes_triad(ax, X[k], 0.25 * span)
    f = w[k, :3]
    fn = float(np.linalg.norm(f))
    if fn > 0:
        d = f / fn * 0.4 * span  # direction in F, drawn at E (the F/T frame sits at the wrist)
        ax.quiver(*p[k], *(X[k, :3, :3] @ d), color="tab:orange", lw=2)
    _equal_3d(ax, np.r_[p, p[k:k + 1] + span * 0.4])
    ax.set_title(f"X_WE at step {step}; force |f| = {fn:.2f} N (orange)", fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax2 = fig.add_subplot(1, 2, 2)
    for i, name in enumerate(WRENCH_NAMES[:3]):
        ax2.plot(t, w[:, i], label=f"{name} [N]")
    ax3 = ax2.twinx()
    for i, name in enumerate(WRENCH_NAMES[3:], start=3):
        ax3.plot(t, w[:, i], ls="--", label=f"{name} [N*m]")
    ax2.axvline(t[k], color="k", lw=1)
    ax2.set_xlabel("time since the episode's first sample [s]")
    ax2.set_title(f"{episode_id}: wrench (forces solid, torques dashed)", fontsize=9)
    h1, l1 = ax2.get_legend_handles_labels()
    h2, l2 = ax3.get_legend_handles_labels()
    ax2.legend(h1 + h2, l1 + l2, fontsize=7, ncol=2, loc="best")
    fig.tight_layout()
    _save(fig, out_png)


@renderer("contact_dynamics")
def render_contact_dynamics(dataset_dir: Path, manifest: dict, episode_id: str, step: int, out_png: Path) -> None:
    """The window's first cloud in E_t with the label line; that step's wrench."""
    from contactkit.datasets.view import WRENCH_NAMES

    s, _ = read_sample(dataset_dir, episode_id, step)
    pts = np.asarray(s["points"][0], np.float64)
    pts = pts[_subsample(pts, 3000)]
    fig = _figure(10, 4.2)
    ax = fig.add_subplot(1, 2, 1, projection="3d", computed_zorder=False)  # the line on top
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=pts[:, 2], cmap="viridis", s=2, depthshade=False)
    _axes_triad(ax, np.eye(4), 0.03)
    contact = bool(s["contact"][0])
    if contact:
        line = np.asarray(s["line"][0], np.float64)
        ax.plot(line[:, 0], line[:, 1], line[:, 2], color="tab:red", lw=4, label="contact line (label)", zorder=5)
        ax.legend(fontsize=8, loc="upper left")
    _equal_3d(ax, pts)
    ax.set_title(f"window {int(s['step'])}: cloud in E_t ({len(s['points'][0])} points), "
                 f"{'contact' if contact else 'no contact'}", fontsize=9)
    ax.set_xlabel("x_E [m]")
    ax.set_ylabel("y_E [m]")
    ax.set_zlabel("z_E [m]")
    ax2 = fig.add_subplot(1, 2, 2)
    w = np.asarray(s["wrench"][0], np.float64)
    ax2.bar(range(6), w, color=["tab:blue"] * 3 + ["tab:purple"] * 3)
    ax2.set_xticks(range(6), [f"{n}\n[{'N' if n[0] == 'f' else 'N*m'}]" for n in WRENCH_NAMES])
    ax2.axhline(0, color="k", lw=0.5)
    T = len(s["contact"])
    labels = "".join("1" if c else "0" for c in s["contact"])
    ax2.set_title(f"wrench c_w in E_t; window of {T} steps, contact {labels}", fontsize=9)
    fig.tight_layout()
    _save(fig, out_png)


@renderer("ndcf")
def render_ndcf(dataset_dir: Path, manifest: dict, episode_id: str, step: int, out_png: Path) -> None:
    """Deformed mesh with contact faces, the contact patch from below, the partial cloud by camera."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from contactkit.datasets.view import CAMERA_PALETTE, CONTACT_RGB, _mesh_contact_colors

    s, _ = read_sample(dataset_dir, episode_id, step)
    verts = np.asarray(s["mesh_vertices"], np.float64)
    tris = np.asarray(s["mesh_triangles"], np.int64)
    surface, contact = np.asarray(s["surface_points"], np.float64), np.asarray(s["surface_contact"], bool)
    # a face is in contact when the surface point nearest its centre is
    centres = verts[tris].mean(1)
    face_contact = np.all(_mesh_contact_colors(centres, surface, contact) == np.array(CONTACT_RGB, np.uint8), axis=1)
    # the quarter of the sponge along z_E that holds the contact: the pressed face
    z = surface[:, 2]
    top = bool(contact.any() and z[contact].mean() > 0.5 * (z.min() + z.max()))
    if len(z):
        near = np.flatnonzero(z >= z.max() - 0.25 * np.ptp(z) if top else z <= z.min() + 0.25 * np.ptp(z))
    else:
        near = np.zeros(0, np.int64)
    i = near[_subsample(near, 6000)]
    fig = _figure(13, 4.4)
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    colors = np.where(face_contact[:, None], np.array([0.9, 0.25, 0.15, 1.0]), np.array([0.75, 0.78, 0.85, 1.0]))
    ax.add_collection3d(Poly3DCollection(verts[tris], facecolors=colors, edgecolors=(0, 0, 0, 0.08), linewidths=0.2))
    _equal_3d(ax, verts)
    ax.view_init(elev=35 if top else -35, azim=-60)  # looking at the pressed face
    ax.set_title(f"deformed mesh ({len(tris)} faces), contact in red", fontsize=9)
    ax2 = fig.add_subplot(1, 3, 2)
    ax2.scatter(surface[i, 0], surface[i, 1], c=np.where(contact[i], "tab:red", "lightgray"), s=2)
    ax2.set_aspect("equal")
    ax2.set_xlabel("x_E [m]")
    ax2.set_ylabel("y_E [m]")
    ax2.set_title(f"pressed face ({'top' if top else 'bottom'} quarter along z_E): {int(contact.sum())} of "
                  f"{len(contact)} points in contact\ncontact area {float(s['contact_area']) * 1e4:.2f} cm^2",
                  fontsize=9)
    ax3 = fig.add_subplot(1, 3, 3, projection="3d")
    partial = np.asarray(s["partial_points"], np.float64)
    j = _subsample(partial, 4000)
    cams = np.asarray(s["partial_camera"], np.int64)[j] % len(CAMERA_PALETTE)
    ax3.scatter(partial[j, 0], partial[j, 1], partial[j, 2], c=CAMERA_PALETTE[cams] / 255.0, s=2, depthshade=False)
    _equal_3d(ax3, verts)
    f = np.asarray(s["wrench"], np.float64)[:3]
    ax3.set_title(f"partial cloud by camera; |f| = {np.linalg.norm(f):.1f} N", fontsize=9)
    fig.suptitle(f"{episode_id} copy {step} (rotation {int(s['rotation'])}"
                 f"{', mirrored' if bool(s['mirrored']) else ''})", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    _save(fig, out_png)


@renderer("deformable_rigid")
def render_deformable_rigid(dataset_dir: Path, manifest: dict, episode_id: str, step: int, out_png: Path) -> None:
    """The window's first step in E_k, seen along the plane of motion (x–z of W) and in 3-D: the tool's cloud,
    the block's vertices (on the table in red), the tool's contact point and force, the table's forces."""
    s, _ = read_sample(dataset_dir, episode_id, step)
    n = int(s["n_vertices"])
    X_WE = np.asarray(s["X_WE"][0], np.float64)

    def W(p):
        p = np.asarray(p, np.float64).reshape(-1, 3)
        return p @ X_WE[:3, :3].T + X_WE[:3, 3]

    def Wv(v):
        return np.asarray(v, np.float64).reshape(-1, 3) @ X_WE[:3, :3].T

    tool = W(s["tool_points"][0])
    verts = np.asarray(s["object_vertices"][0, :n], np.float64)
    v_W, flag = W(verts[:, :3]), verts[:, 3] > 0.5
    p_tool, f_tool = W(s["tool_point"][0])[0], Wv(s["tool_force"][0])[0]
    act = np.asarray(s["env_active"][0, :n], bool)
    p_env, f_env = W(s["env_points"][0, :n][act]), Wv(s["env_forces"][0, :n][act])
    scale = 0.02 / max(float(np.linalg.norm(f_tool)), 1e-6)  # the tool force drawn 2 cm long
    fig = _figure(10, 4.6)
    ax = fig.add_subplot(1, 2, 1)
    ax.scatter(tool[:, 0], tool[:, 2], s=1, c="tab:blue", label="tool cloud")
    ax.scatter(v_W[:, 0], v_W[:, 2], s=18, c=np.where(flag, "tab:red", "gray"), label="block vertices")
    ax.quiver([p_tool[0]], [p_tool[2]], [f_tool[0] * scale], [f_tool[2] * scale], color="tab:purple",
              angles="xy", scale_units="xy", scale=1, label="tool force")
    if len(p_env):
        ax.quiver(p_env[:, 0], p_env[:, 2], f_env[:, 0] * scale, f_env[:, 2] * scale, color="tab:green",
                  angles="xy", scale_units="xy", scale=1, label="table forces")
    ax.set_aspect("equal")
    ax.set_xlabel("x_W [m]")
    ax.set_ylabel("z_W [m]")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(f"|f_tool| = {np.linalg.norm(f_tool):.2f} N, {int(act.sum())} table contacts", fontsize=9)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    j = _subsample(tool, 3000)
    ax3.scatter(tool[j, 0], tool[j, 1], tool[j, 2], s=1, c="tab:blue", depthshade=False)
    ax3.scatter(v_W[:, 0], v_W[:, 1], v_W[:, 2], s=18, c=np.where(flag, "tab:red", "gray"), depthshade=False)
    _axes_triad(ax3, X_WE, 0.03)
    _equal_3d(ax3, np.concatenate([tool, v_W]))
    fig.suptitle(f"{episode_id} window {step} (steps {int(s['step'])}..{int(s['step']) + len(s['t_ns']) - 1})",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    _save(fig, out_png)


@renderer("tactile_depth")
def render_tactile_depth(dataset_dir: Path, manifest: dict, episode_id: str, step: int, out_png: Path) -> None:
    """The sensor's reference and tactile frames, the depth label (mm) and its contact mask, side by side."""
    s, _ = read_sample(dataset_dir, episode_id, step)
    depth = np.asarray(s["depth"], np.float64) * 1e3
    fig = _figure(12, 3.4)
    side = "left" if int(s["side"]) == 0 else "right"
    for i, (img, title) in enumerate(((s["reference"], "reference (frame 0)"), (s["image"], f"tactile {side}"))):
        ax = fig.add_subplot(1, 4, i + 1)
        ax.imshow(img)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(1, 4, 3)
    im = ax.imshow(depth, cmap="viridis")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="depth [mm]")
    ax.set_title(f"depth label, max {depth.max():.2f} mm", fontsize=9)
    ax.axis("off")
    ax = fig.add_subplot(1, 4, 4)
    ax.imshow(np.asarray(s["mask"], bool), cmap="gray")
    ax.set_title(f"contact mask ({int(np.sum(s['mask']))} px)", fontsize=9)
    ax.axis("off")
    fig.suptitle(f"{episode_id} sample {step} (grasp {int(s['grasp'])})", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    _save(fig, out_png)


_DELTA_NAMES = ("ωx", "ωy", "ωz", "vx", "vy", "vz")
_WRENCH_NAMES = ("fx", "fy", "fz", "τx", "τy", "τz")


@renderer("tactile_grasp")
def render_tactile_grasp(dataset_dir: Path, manifest: dict, episode_id: str, step: int, out_png: Path) -> None:
    """Both sensors' reference and tactile frames, then the δ label (mrad, mm) and the wrench label (N, N·mm)."""
    s, _ = read_sample(dataset_dir, episode_id, step)
    fig = _figure(12, 5.6)
    for i, key in enumerate(("reference_left", "image_left", "reference_right", "image_right")):
        ax = fig.add_subplot(2, 4, i + 1)
        ax.imshow(s[key])
        ax.set_title(key.replace("_", " "), fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(2, 2, 3)
    delta = np.asarray(s["delta"], np.float64) * 1e3
    if bool(s["has_delta"]):
        ax.bar(_DELTA_NAMES, delta, color=["tab:orange"] * 3 + ["tab:blue"] * 3)
        ax.set_title("δ label [mrad, mm] (P)", fontsize=9)
    else:
        ax.text(0.5, 0.5, "δ not labelled (object not fixture-held)", ha="center", va="center", fontsize=9)
        ax.set_xticks([])
    ax.axhline(0, color="k", lw=0.5)
    ax = fig.add_subplot(2, 2, 4)
    w = np.asarray(s["wrench"], np.float64) * np.array([1, 1, 1, 1e3, 1e3, 1e3])
    ax.bar(_WRENCH_NAMES, w, color=["tab:red"] * 3 + ["tab:green"] * 3)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_title(f"wrench label [N, N·mm] (P); contact {bool(s['contact'])}", fontsize=9)
    fig.suptitle(f"{episode_id} sample {step} (grasp {int(s['grasp'])})", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    _save(fig, out_png)


@renderer("tacgraph")
def render_tacgraph(dataset_dir: Path, manifest: dict, episode_id: str, step: int, out_png: Path) -> None:
    """The poke episode in W: the environment mesh, the grasp frame's path, the visual cloud, the Eq. 6.12
    contact points with their forces; beside it the grasp wrench's force over the frames (contact shaded)
    and both tactile frames at the first contact."""
    s, _ = read_sample(dataset_dir, episode_id, step)
    X_WN = np.asarray(s["X_WN"], np.float64)
    env = np.asarray(s["environment_vertices"], np.float64) @ X_WN[:3, :3].T + X_WN[:3, 3]
    g = np.asarray(s["g"], np.float64)
    contact = np.asarray(s["contact"], bool)
    c, f = np.asarray(s["contact_point"], np.float64), np.asarray(s["contact_force"], np.float64)
    fig = _figure(13, 5.2)
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax3.plot_trisurf(env[:, 0], env[:, 1], env[:, 2], triangles=np.asarray(s["environment_faces"]),
                     color=(0.8, 0.8, 0.8, 0.35), edgecolor=(0.5, 0.5, 0.5, 0.3), linewidth=0.2)
    ax3.plot(g[:, 0, 3], g[:, 1, 3], g[:, 2, 3], color="tab:blue", lw=1, label="grasp frame path")
    pts = np.asarray(s["visual_points"], np.float64)
    if len(pts):
        j = _subsample(pts, 2000)
        ax3.scatter(pts[j, 0], pts[j, 1], pts[j, 2], s=1, c="tab:gray", depthshade=False, label="visual cloud")
    k = np.flatnonzero(contact & np.isfinite(c[:, 0]))
    if len(k):
        scale = 0.02 / max(float(np.linalg.norm(f[k], axis=1).max()), 1e-6)
        ax3.scatter(c[k, 0], c[k, 1], c[k, 2], s=20, c="tab:red", depthshade=False, label="contact (Eq. 6.12)")
        ax3.quiver(c[k, 0], c[k, 1], c[k, 2], f[k, 0] * scale, f[k, 1] * scale, f[k, 2] * scale, color="tab:purple")
    _equal_3d(ax3, np.concatenate([env, g[:, :3, 3]]))
    ax3.legend(fontsize=7, loc="upper left")
    ax3.set_title("environment, gripper path, contacts and forces (W)", fontsize=9)
    ax = fig.add_subplot(2, 4, 3)
    w = np.asarray(s["wrench"], np.float64)
    frames = np.arange(len(w))
    ax.plot(frames, np.linalg.norm(w[:, :3], axis=1), "o-", ms=3, color="tab:red")
    for i in np.flatnonzero(contact):
        ax.axvspan(i - 0.5, i + 0.5, color="tab:orange", alpha=0.25, lw=0)
    ax.set_xlabel("frame")
    ax.set_ylabel("|f| in P [N]")
    ax.set_title("grasp wrench (contact shaded)", fontsize=9)
    first = int(k[0]) if len(k) else int(np.argmax(np.asarray(s["grasped"], bool)))
    for i, side in enumerate(("left", "right")):
        ax = fig.add_subplot(2, 4, 7 + i)
        ax.imshow(np.asarray(s[f"images_{side}"][first]))
        ax.set_title(f"{side}, frame {first}", fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(2, 4, 4)
    ax.imshow(np.asarray(s["reference_left"]))
    ax.set_title("left reference", fontsize=9)
    ax.axis("off")
    fig.suptitle(f"{episode_id}: {len(frames)} frames, {int(contact.sum())} in contact", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    _save(fig, out_png)


def render_step(dataset_dir: Path, episode_id: str, step: int, out_png: Path) -> Path:
    """Write the picture of one sample of a dataset (any kind in :data:`RENDERERS`) as a PNG; returns its path."""
    dataset_dir = Path(dataset_dir)
    manifest, fn = read_manifest_entry(dataset_dir, RENDERERS)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fn(dataset_dir, manifest, episode_id, int(step), out_png)
    return out_png


# --------------------------------------------------------------------------- a labelled scan


def plot_contact_line(points_W: np.ndarray, label, out_png: Path, max_points: int = 6000) -> Path:
    """PNG of a scan (subsampled), its fitted table plane and the contact line (``label contact-line --png``).

    label: the :class:`~contactkit.pipeline.labelers.contact_line.ContactLineLabel` of the scan.
    Drawn in the table's frame (u, v in the plane, height along its normal), whatever the scan's
    frame: a 3D view with the plane as a grey rectangle, and the view along the normal. Points are
    coloured by their height above the table, the line is red.
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from contactkit.geometry.planes import plane_basis

    pts = np.asarray(points_W, np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    R = plane_basis(label.plane)  # columns u, v, n
    origin = pts.mean(0) - (pts.mean(0) @ R[:, 2] + float(label.plane[3])) * R[:, 2]  # on the plane
    q = (pts - origin) @ R  # (u, v, height above the table)
    near = np.flatnonzero(q[:, 2] < 0.03)  # the table and what is within 3 cm of it: walls and arms are off
    sub = near[_subsample(near, max_points)]
    Q = q[sub]
    line = None if label.line_W is None else (np.asarray(label.line_W, np.float64) - origin) @ R
    hmax = max(10.0, float(np.percentile(Q[:, 2] * 1e3, 99)) if len(Q) else 10.0)
    fig = _figure(11, 4.6)
    ax = fig.add_subplot(1, 2, 1, projection="3d", computed_zorder=False)  # the line on top
    if len(Q):
        lo, hi = Q[:, :2].min(0), Q[:, :2].max(0)
        ax.add_collection3d(Poly3DCollection([[(lo[0], lo[1], 0), (hi[0], lo[1], 0), (hi[0], hi[1], 0),
                                               (lo[0], hi[1], 0)]], facecolors=(0.5, 0.5, 0.5, 0.2),
                                             edgecolors="gray"))
    sc = ax.scatter(Q[:, 0], Q[:, 1], Q[:, 2], c=Q[:, 2] * 1e3, cmap="viridis", s=1.5, depthshade=False,
                    vmin=-2, vmax=hmax)
    fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.12, label="height above the table [mm]")
    if line is not None:
        ax.plot(line[:, 0], line[:, 1], line[:, 2], color="tab:red", lw=4, label="contact line", zorder=5)
        ax.legend(fontsize=8, loc="upper left")
    _equal_3d(ax, Q if len(Q) else q)
    ax.set_xlabel("u [m]")
    ax.set_ylabel("v [m]")
    ax.set_zlabel("height [m]")
    ax.set_title(f"scan ({len(sub)} of {len(pts)} points), table plane (grey), line", fontsize=9)
    ax2 = fig.add_subplot(1, 2, 2)
    ax2.scatter(Q[:, 0], Q[:, 1], c=Q[:, 2] * 1e3, cmap="viridis", s=1.5, vmin=-2, vmax=hmax)
    if line is not None:
        ax2.plot(line[:, 0], line[:, 1], color="tab:red", lw=3)
    ax2.set_aspect("equal")
    ax2.set_xlabel("u (table) [m]")
    ax2.set_ylabel("v (table) [m]")
    state = "contact" if label.contact else "no contact"
    ax2.set_title(f"along the table normal: {state}, {label.n_points} points in the line's cluster", fontsize=9)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    _save(fig, out_png)
    return out_png
