"""Pieces the Drake FEM sources share (the press of chapter IV, the push/pivot of chapter V).

- :func:`add_pd_chain`: a wrist on a serial chain of actuated prismatic and revolute joints, each driven
  by the plant's *implicit* PD (an explicit PD force diverges at useful gains);
- :func:`add_welded_sponge`: a deformable sponge registered from a tet VTK and its mount face welded to
  the wrist with ``AddFixedConstraint``;
- :func:`run_isolated`: a simulation in a forked child process, so that a Drake abort (a C++ assertion),
  a segfault or a hang becomes an :class:`~contactkit.errors.EpisodeError` for that unit alone, and a
  driver killed from outside takes its simulation child with it.

Drake is imported inside the functions: importing this module needs numpy only.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from contactkit.errors import ContactkitError, EpisodeError

__all__ = ["JointSpec", "add_pd_chain", "add_welded_sponge", "run_isolated"]

#: One joint of a wrist chain: (name, "prismatic" | "revolute", axis (3,) in the parent frame, (kp, kd)).
JointSpec = tuple[str, str, Sequence[float], tuple[float, float]]


def add_pd_chain(plant, joints: Sequence[JointSpec], wrist_mass: float, link_mass: float = 0.01,
                 link_size: float = 0.02):
    """Add a serial chain world → links → wrist of implicit-PD actuated joints; returns the wrist body.

    The last joint's child is the body ``wrist`` (mass ``wrist_mass``); the bodies between are
    ``link_<joint name>`` with ``link_mass`` (a little mass keeps the mass matrix well conditioned;
    their weight is in τ_g). Each joint gets an actuator ``<name>_actuator`` with PD gains (kp, kd):
    drive it through the plant's desired-state input port.
    """
    from pydrake.multibody.tree import PdControllerGains, PrismaticJoint, RevoluteJoint, SpatialInertia

    parent = plant.world_body()
    last = len(joints) - 1
    for i, (name, kind, axis, (kp, kd)) in enumerate(joints):
        mass = wrist_mass if i == last else link_mass
        body = plant.AddRigidBody("wrist" if i == last else f"link_{name}",
                                  SpatialInertia.SolidBoxWithMass(mass, link_size, link_size, link_size))
        if kind == "prismatic":
            joint = plant.AddJoint(PrismaticJoint(name, parent.body_frame(), body.body_frame(), axis))
        elif kind == "revolute":
            joint = plant.AddJoint(RevoluteJoint(name, parent.body_frame(), body.body_frame(), axis))
        else:
            raise ContactkitError(f"joint {name!r}: kind must be prismatic or revolute, got {kind!r}")
        plant.AddJointActuator(f"{name}_actuator", joint).set_controller_gains(PdControllerGains(p=kp, d=kd))
        parent = body
    return parent


def add_welded_sponge(plant, sponge_vtk: Path, X_WE0: np.ndarray, wrist, *, youngs_modulus: float,
                      poissons_ratio: float, mass_density: float, stiffness_damping: float, friction,
                      size: float, cells: int) -> Any:
    """Register the sponge tet mesh (written in E) at ``X_WE0`` and weld its mount face (E's z = 0) to ``wrist``.

    friction: a Drake ``CoulombFriction``. Returns the deformable body id. Drake checks the material
    with C++ assertions that abort the process: validate it first, and call this in an isolated child.
    """
    from pydrake.geometry import AddContactMaterial, Box, GeometryInstance, IllustrationProperties, Mesh, \
        ProximityProperties
    from pydrake.math import RigidTransform
    from pydrake.multibody.fem import DeformableBodyConfig

    dm = plant.mutable_deformable_model()
    body_cfg = DeformableBodyConfig()
    body_cfg.set_youngs_modulus(youngs_modulus)
    body_cfg.set_poissons_ratio(poissons_ratio)
    body_cfg.set_mass_density(mass_density)
    body_cfg.set_stiffness_damping_coefficient(stiffness_damping)
    geom = GeometryInstance(RigidTransform(np.asarray(X_WE0)), Mesh(str(sponge_vtk)), "sponge")
    sprops = ProximityProperties()
    AddContactMaterial(friction=friction, properties=sprops)
    geom.set_proximity_properties(sprops)
    geom.set_illustration_properties(IllustrationProperties())
    body_id = dm.RegisterDeformableBody(geom, body_cfg, 1.0)
    # Weld the mount face (z = 0 in E) to the wrist; the reference mesh is written in E.
    dm.AddFixedConstraint(body_id, wrist, RigidTransform(), Box(2 * size, 2 * size, 0.1 * size / cells),
                          RigidTransform())
    return body_id


def run_isolated(fn: Callable[[], Any], unit: str, timeout_s: float | None = None) -> Any:
    """``fn()`` in a forked child process; its result comes back pickled.

    Drake reports some failures by aborting the process (C++ assertions); running each unit in its own
    process turns a crash or a hang into an EpisodeError for that unit instead of killing the whole
    generation. ``unit`` (the episode id) starts every message. An EpisodeError raised by ``fn`` comes
    back as one (with its ``retry``); any other exception as a ContactkitError with its type and message;
    a timeout is retried, an abort or segfault is not.
    """
    import multiprocessing as mp
    import pickle
    import signal
    import traceback

    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)

    parent = os.getpid()

    def child() -> None:
        # a driver stopped from outside (SIGTERM, SIGKILL: no cleanup runs) takes this child with it
        from contactkit.pipeline.runner import die_with_parent

        die_with_parent()
        if os.getppid() != parent:  # it was gone before the line above took effect
            os._exit(1)
        try:
            payload = ("ok", fn())
        except EpisodeError as exc:
            payload = ("episode", str(exc), exc.retry)
        except BaseException as exc:  # noqa: BLE001 - reported to the parent
            payload = ("error", f"{type(exc).__name__}: {exc}", traceback.format_exc(limit=4))
        send.send_bytes(pickle.dumps(payload))
        send.close()

    proc = ctx.Process(target=child, daemon=True)
    proc.start()
    send.close()
    try:
        if not recv.poll(timeout_s):
            proc.kill()
            raise EpisodeError(f"{unit}: simulation timed out after {timeout_s:g} s", retry=True)
        try:
            payload = pickle.loads(recv.recv_bytes())
        except EOFError:
            proc.join(5)
            if proc.exitcode is None:
                proc.kill()
            # An abort (a Drake assertion) or a segfault repeats with the same unit; anything else (a kill
            # from outside, out of memory, the child failing to send its result) may not.
            crash = proc.exitcode in (-signal.SIGABRT, -signal.SIGSEGV)
            raise EpisodeError(f"{unit}: Drake simulation crashed (exit code {proc.exitcode})",
                               retry=not crash) from None
    finally:
        proc.join(5)
        recv.close()
    if payload[0] == "ok":
        return payload[1]
    if payload[0] == "episode":
        raise EpisodeError(payload[1], retry=payload[2])
    raise ContactkitError(f"{unit}: {payload[1]}")
