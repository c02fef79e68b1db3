"""The arm as Foxglove sees it: the URDF's link visuals, posed by Pinocchio forward kinematics of the measured q.

:class:`ArmPoser` reads the URDF the daemon uses (``robot.urdf``; empty = the packaged James URDF) once: the
visual geometry of every link (box, cylinder, sphere or mesh, with its ``<origin>``) and a Pinocchio model (mimic
joints included, :func:`jamesd.model.pinocchio_model`). :meth:`ArmPoser.poses` then maps the joint angles of a state
message (deg, the configuration's joint order, any number of joints) to every link's placement in the URDF's root
frame (m, unit quaternion x, y, z, w).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jamesd.config import RobotConfig
from jamesd.model import URDF_PATH, pinocchio_model

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]

MESH_MEDIA_TYPES = {".stl": "model/stl", ".dae": "model/vnd.collada+xml", ".glb": "model/gltf-binary",
                    ".gltf": "model/gltf+json", ".obj": "model/obj"}


class SceneError(ValueError):
    """The URDF cannot be shown for this configuration (missing joint, unreadable file); the message says which."""


@dataclass(frozen=True)
class Visual:
    """One ``<visual>`` of a URDF link, in the link's frame.

    Attributes:
        link: the link's name (= its Foxglove frame id).
        kind: ``box``, ``cylinder``, ``sphere`` or ``mesh``.
        xyz: the visual's origin (m); ``quat`` its orientation (x, y, z, w).
        size: bounding-box size (m): box ``size``; cylinder (2r, 2r, length) along its z axis; sphere (2r, 2r, 2r);
            a mesh's ``scale``.
        mesh: the mesh file (``mesh`` only), resolved against the URDF's directory; None if it does not exist.
        color: RGBA from the visual's ``<material><color rgba>``, None when not given.
    """

    link: str
    kind: str
    xyz: Vec3
    quat: Quat
    size: Vec3
    mesh: Path | None = None
    color: tuple[float, float, float, float] | None = None


def rpy_quaternion(roll: float, pitch: float, yaw: float) -> Quat:
    """URDF roll-pitch-yaw (rad; R = Rz(yaw) Ry(pitch) Rx(roll)) as a unit quaternion (x, y, z, w)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)


def _numbers(text: str | None, n: int, default: float = 0.0) -> tuple[float, ...]:
    if not text:
        return (default,) * n
    v = tuple(float(e) for e in text.split())
    if len(v) != n:
        raise SceneError(f"expected {n} numbers, got {text!r}")
    return v


def _resolve_mesh(filename: str, urdf_dir: Path) -> Path | None:
    name = filename.removeprefix("file://")
    if name.startswith("package://"):  # ROS package paths: look for the rest next to the URDF
        name = name.removeprefix("package://").split("/", 1)[-1]
    p = Path(name)
    for cand in (p, urdf_dir / p):
        if cand.is_file():
            return cand
    return None


def read_urdf(path: Path) -> tuple[str, list[Visual]]:
    """The URDF's root link and its links' visuals, plus a stick (a thin cylinder to each child joint) for every
    link without one; SceneError if it does not parse."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise SceneError(f"{path}: cannot read the URDF ({exc})") from None
    links = [e.get("name", "") for e in root.findall("link")]
    children = {j.find("child").get("link") for j in root.findall("joint") if j.find("child") is not None}
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise SceneError(f"{path}: expected one root link, found {roots}")
    visuals: list[Visual] = []
    for link in root.findall("link"):
        name = link.get("name", "")
        for vis in link.findall("visual"):
            org = vis.find("origin")
            xyz = _numbers(None if org is None else org.get("xyz"), 3)
            rpy = _numbers(None if org is None else org.get("rpy"), 3)
            color_el = vis.find("material/color")
            color = _numbers(color_el.get("rgba"), 4) if color_el is not None else None
            geom = vis.find("geometry")
            shape = next(iter(geom), None) if geom is not None else None
            if shape is None:
                continue
            mesh = None
            if shape.tag == "box":
                size = _numbers(shape.get("size"), 3)
            elif shape.tag == "cylinder":
                r, length = float(shape.get("radius", 0)), float(shape.get("length", 0))
                size = (2 * r, 2 * r, length)
            elif shape.tag == "sphere":
                r = float(shape.get("radius", 0))
                size = (2 * r, 2 * r, 2 * r)
            elif shape.tag == "mesh":
                size = _numbers(shape.get("scale"), 3, 1.0)
                mesh = _resolve_mesh(shape.get("filename", ""), path.parent)
            else:
                continue
            visuals.append(Visual(name, shape.tag, xyz, rpy_quaternion(*rpy), size, mesh, color))  # type: ignore[arg-type]
    return roots[0], visuals + _sticks(root, {v.link for v in visuals})


STICK_DIAMETER_M = 0.02
STICK_COLOR = (0.55, 0.6, 0.7, 1.0)


def _sticks(root: ET.Element, drawn: set[str]) -> list[Visual]:
    """For a link without any visual (a URDF made from a DH table, say), a cylinder from its origin to each child
    joint's origin, in the link's frame: the arm is seen as a stick figure rather than not at all."""
    out: list[Visual] = []
    for joint in root.findall("joint"):
        parent = joint.find("parent")
        link = parent.get("link", "") if parent is not None else ""
        if not link or link in drawn:
            continue
        org = joint.find("origin")
        v = np.array(_numbers(None if org is None else org.get("xyz"), 3))
        length = float(np.linalg.norm(v))
        if length < 1e-3:
            continue
        out.append(Visual(link, "cylinder", tuple((v / 2).tolist()), _z_to(v / length),  # type: ignore[arg-type]
                          (STICK_DIAMETER_M, STICK_DIAMETER_M, length), None, STICK_COLOR))
    return out


def _z_to(u: np.ndarray) -> Quat:
    """The unit quaternion (x, y, z, w) turning the z axis onto the unit vector ``u``."""
    c = float(u[2])
    if c < -1 + 1e-12:
        return (1.0, 0.0, 0.0, 0.0)  # half a turn about x
    axis = np.cross((0.0, 0.0, 1.0), u)  # |axis| = sin(angle)
    w = math.sqrt((1 + c) / 2)  # cos(angle / 2)
    k = 1 / (2 * w)  # sin(angle / 2) / sin(angle)
    return (float(axis[0] * k), float(axis[1] * k), float(axis[2] * k), w)


def urdf_path(robot: RobotConfig, config_dir: Path | None = None) -> Path:
    """The URDF the daemon uses: ``robot.urdf`` (relative to the working directory, else to ``config_dir``), or
    the packaged James URDF when it is empty."""
    if not robot.urdf:
        return URDF_PATH
    p = Path(robot.urdf)
    if not p.is_absolute() and not p.is_file() and config_dir is not None and (config_dir / p).is_file():
        return config_dir / p
    return p


class ArmPoser:
    """Link placements of the arm from joint angles (Pinocchio forward kinematics of the configuration's URDF).

    Attributes:
        root: the URDF's root link (the frame everything is expressed in).
        links: the links placed by :meth:`poses` (every URDF link, the root excluded).
        visuals: the links' visual geometry.
        n_joints: the configuration's joint count (the length of the state's ``q``).
    """

    def __init__(self, robot: RobotConfig, urdf: Path) -> None:
        import pinocchio as pin

        self._pin = pin
        self.urdf = urdf
        self.root, self.visuals = read_urdf(urdf)
        try:
            self.model = pinocchio_model(urdf)
        except (OSError, ValueError) as exc:
            raise SceneError(str(exc)) from None
        self._data = self.model.createData()
        m = self.model
        self.names = tuple(j.name for j in robot.joints)
        self.n_joints = len(self.names)
        idx = []
        for name in self.names:
            if not m.existJointName(name):
                raise SceneError(f"{urdf}: no joint '{name}' (a joint of the configuration)")
            idx.append(m.joints[m.getJointId(name)].idx_q)
        if sorted(idx) != list(range(m.nq)):
            raise SceneError(f"{urdf}: the configuration's joints {self.names} do not cover the model's {m.nq} "
                             "coordinates")
        self._idx_q = np.array(idx, dtype=np.intp)
        self._q = np.zeros(m.nq)
        self.links: tuple[str, ...] = tuple(
            f.name for f in m.frames if f.type == pin.FrameType.BODY and f.name != self.root)
        self._fids = [m.getFrameId(n, pin.FrameType.BODY) for n in self.links]

    def poses(self, q_deg: Sequence[float]) -> list[tuple[str, Vec3, Quat]]:
        """Every link's placement (name, translation m, quaternion x y z w) in the root frame at ``q_deg``
        (deg, configuration order). Raises ValueError when the count is not :attr:`n_joints` or a value is
        not finite."""
        if len(q_deg) != self.n_joints:
            raise ValueError(f"{len(q_deg)} joint angles, the configuration has {self.n_joints}")
        q = np.radians(np.asarray(q_deg, dtype=float))
        if not np.all(np.isfinite(q)):
            raise ValueError("joint angles not finite")
        pin = self._pin
        self._q[self._idx_q] = q
        pin.forwardKinematics(self.model, self._data, self._q)
        pin.updateFramePlacements(self.model, self._data)
        out = []
        for name, fid in zip(self.links, self._fids, strict=True):
            M = self._data.oMf[fid]
            t = M.translation
            c = pin.Quaternion(M.rotation).coeffs()  # x, y, z, w
            out.append((name, (float(t[0]), float(t[1]), float(t[2])),
                        (float(c[0]), float(c[1]), float(c[2]), float(c[3]))))
        return out
