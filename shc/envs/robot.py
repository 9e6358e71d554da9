"""The Unitree G1 scene: Menagerie model -> MjSpec edits -> MjModel.

Everything here runs on the host, once, when an environment is built.

* The Menagerie ``unitree_g1`` MJX model is found through ``mujoco-menagerie``
  (set ``MENAGERIE_ROOT`` to a folder holding ``unitree_g1/`` for offline use).
* Scenes are edited with :class:`mujoco.MjSpec`, never XML string templates.
* ``strip_meshes`` removes the visual meshes (training and the GPU never need
  them; mesh geoms have density 0 and no contacts, so dynamics are unchanged).
* ``contacts`` selects the physics contact pairs: ``"feet"`` keeps only the six
  foot-floor pairs (the fast default; self-collision and robot-obstacle contact
  are detected geometrically in :mod:`shc.envs.geometry`), ``"menagerie"`` keeps
  all 49 pairs of the shipped scene.
* Obstacle slots are mocap bodies carrying one primitive each, with no contacts
  (contype = conaffinity = 0). Their *true* shape and pose live in the
  environment state (:class:`shc.envs.obstacles.Obstacles`); the mocap bodies
  mirror them for rendering and for the C-MuJoCo runner. Unused slots park far
  away.
* A LiDAR site sits on ``torso_link`` at the G1's built-in Mid-360 mount
  (xyz 0.0002835 0.00003 0.428434, rpy pi 0.0511 0: mounted upside down).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

import mujoco
import numpy as np

from shc.envs import obstacles as obs_lib

LIDAR_SITE = "lidar"
LIDAR_MOUNT_POS = (0.0002835, 0.00003, 0.428434)
LIDAR_MOUNT_RPY = (np.pi, 0.0511, 0.0)
PARK_POS = obs_lib.PARK_POS

# Obstacle kind -> MuJoCo geom type (the one map; the LiDAR and tests use it too).
MJ_GEOM_TYPE = {
    obs_lib.BOX: mujoco.mjtGeom.mjGEOM_BOX,
    obs_lib.CAPSULE: mujoco.mjtGeom.mjGEOM_CAPSULE,
    obs_lib.CYLINDER: mujoco.mjtGeom.mjGEOM_CYLINDER,
    obs_lib.SPHERE: mujoco.mjtGeom.mjGEOM_SPHERE,
}


class ModelNotFoundError(RuntimeError):
    """The Menagerie G1 model could not be located."""


def rpy_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ROS-style fixed-axis roll-pitch-yaw -> MuJoCo quaternion (w, x, y, z)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def g1_dir() -> pathlib.Path:
    """The folder of the Menagerie ``unitree_g1`` model (downloads it if needed)."""
    root = os.environ.get("MENAGERIE_ROOT")
    try:
        import mujoco_menagerie
        path = pathlib.Path(mujoco_menagerie.get("unitree_g1").path())
    except Exception as e:  # noqa: BLE001 - re-raised with the fix in the message
        raise ModelNotFoundError(
            "could not locate the Menagerie 'unitree_g1' model "
            f"(MENAGERIE_ROOT={root!r}): {e}. Install 'mujoco-menagerie' with network "
            "access, or set MENAGERIE_ROOT to a folder that holds unitree_g1/scene_mjx.xml "
            "(in this repository's CI: MENAGERIE_ROOT=../shared/menagerie)."
        ) from e
    if not (path / "scene_mjx.xml").is_file():
        raise ModelNotFoundError(
            f"{path} has no scene_mjx.xml; set MENAGERIE_ROOT to a folder holding "
            "unitree_g1/scene_mjx.xml and unitree_g1/g1_mjx.xml"
        )
    return path


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Static indices of the compiled scene (host-side numpy/ints)."""

    slot_kinds: tuple[int, ...]
    obstacle_body_ids: np.ndarray  # [K] body ids of the mocap slots
    obstacle_mocap_ids: np.ndarray  # [K]
    obstacle_geom_ids: np.ndarray  # [K]
    lidar_site_id: int
    torso_body_id: int
    pelvis_body_id: int
    floor_geom_id: int
    foot_site_ids: np.ndarray  # [2] left, right
    foot_geom_ids: np.ndarray  # [2, 3] foot capsules per foot (floor contact geoms)
    robot_geom_ids: np.ndarray  # collision geoms of the robot (non-visual)
    self_pairs: np.ndarray  # [P, 2] robot-robot geom pairs checked for self-collision
    default_qpos: np.ndarray  # [nq] "knees_bent" keyframe
    default_ctrl: np.ndarray  # [nu]
    joint_lower: np.ndarray  # [nu] actuated joint range
    joint_upper: np.ndarray


def build_spec(*, strip_meshes: bool = True, contacts: str = "feet",
               slot_kinds: tuple[int, ...] = obs_lib.DEFAULT_SLOTS,
               timestep: float = 0.004, iterations: int = 3,
               ls_iterations: int = 5) -> mujoco.MjSpec:
    """The G1 scene as an editable :class:`mujoco.MjSpec`."""
    if contacts not in ("feet", "menagerie"):
        raise ValueError(f"unknown contacts {contacts!r}; expected 'feet' or 'menagerie'")
    spec = mujoco.MjSpec.from_file(str(g1_dir() / "scene_mjx.xml"))
    if strip_meshes:
        for g in list(spec.geoms):
            if g.type == mujoco.mjtGeom.mjGEOM_MESH:
                spec.delete(g)
        for m in list(spec.meshes):
            spec.delete(m)
    if contacts == "feet":
        for p in list(spec.pairs):
            if not ("foot" in p.name and "floor" in p.name):
                spec.delete(p)
    spec.option.timestep = timestep
    spec.option.iterations = iterations
    spec.option.ls_iterations = ls_iterations

    torso = spec.body("torso_link")
    torso.add_site(name=LIDAR_SITE, pos=list(LIDAR_MOUNT_POS),
                   quat=list(rpy_to_quat(*LIDAR_MOUNT_RPY)), size=[0.02, 0.02, 0.02],
                   group=5)

    for i, kind in enumerate(slot_kinds):
        if kind not in MJ_GEOM_TYPE:
            raise ValueError(f"unknown obstacle slot kind {kind!r}")
        body = spec.worldbody.add_body(name=f"obstacle_{i}", mocap=True, pos=list(PARK_POS))
        size = obs_lib.DEFAULT_SIZE[kind]
        body.add_geom(name=f"obstacle_{i}_geom", type=MJ_GEOM_TYPE[kind], size=list(size),
                      contype=0, conaffinity=0, rgba=[0.8, 0.4, 0.2, 1.0], group=1)
    return spec


def compile_scene(**kwargs) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compiles the scene and collects the static indices the environment needs."""
    slot_kinds = tuple(kwargs.get("slot_kinds", obs_lib.DEFAULT_SLOTS))
    spec = build_spec(**kwargs)
    model = spec.compile()

    def gid(name):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if i < 0:
            raise KeyError(f"geom {name!r} not in the G1 model")
        return i

    body_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"obstacle_{i}")
                         for i in range(len(slot_kinds))], dtype=np.int32)
    mocap_ids = model.body_mocapid[body_ids].astype(np.int32)
    geom_ids = np.array([gid(f"obstacle_{i}_geom") for i in range(len(slot_kinds))],
                        dtype=np.int32)
    floor = gid("floor")
    robot_geoms = np.array([
        g for g in range(model.ngeom)
        if model.geom_bodyid[g] != 0 and g not in set(geom_ids.tolist())
        and model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH
        and model.geom_group[g] in (3, 4)
    ], dtype=np.int32)

    # Self-collision pairs: the robot-robot pairs of the shipped scene, read from the
    # unedited spec so that they are known whatever physics contact set is chosen.
    full = mujoco.MjSpec.from_file(str(g1_dir() / "scene_mjx.xml"))
    self_pairs = np.array([(gid(p.geomname1), gid(p.geomname2)) for p in full.pairs
                           if "floor" not in (p.geomname1, p.geomname2)], dtype=np.int32)

    foot_geoms = np.array([[gid(f"{s}_foot{k}_collision") for k in (1, 2, 3)]
                           for s in ("left", "right")], dtype=np.int32)

    key = model.key("knees_bent")
    jnt_ids = model.actuator_trnid[:, 0]
    info = SceneInfo(
        slot_kinds=slot_kinds,
        obstacle_body_ids=body_ids,
        obstacle_mocap_ids=mocap_ids,
        obstacle_geom_ids=geom_ids,
        lidar_site_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, LIDAR_SITE),
        torso_body_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso_link"),
        pelvis_body_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pelvis"),
        floor_geom_id=floor,
        foot_site_ids=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s)
                                for s in ("left_foot", "right_foot")], dtype=np.int32),
        foot_geom_ids=foot_geoms,
        robot_geom_ids=robot_geoms,
        self_pairs=self_pairs,
        default_qpos=np.array(key.qpos),
        default_ctrl=np.array(key.ctrl),
        joint_lower=model.jnt_range[jnt_ids, 0].copy(),
        joint_upper=model.jnt_range[jnt_ids, 1].copy(),
    )
    return model, info
