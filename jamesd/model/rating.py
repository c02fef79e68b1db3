"""The arm's rating from its robot description: each joint's rated speed, its URDF ``<limit velocity>``.

The rating is a property of the arm (James: 25 °/s on every joint, ``jamesd/model/build.py``), kept in one place,
the URDF, and read from there: the configuration's joint-speed settings are checked against it at start-up
(docs/safety.md). Standard library only (``xml.etree``), so the check costs no Pinocchio model.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path


class RatingError(ValueError):
    """The URDF does not state a usable rating for a joint (missing, not a number, not positive)."""


class MissingJointError(RatingError):
    """The URDF cannot be read, or has no joint of that name (a mismatch the kinematics reports at start-up)."""


@dataclass(frozen=True)
class JointRating:
    """One joint's rated limits from the URDF's ``<limit effort velocity>``.

    Attributes:
        name: the URDF joint name.
        effort_nm: rated torque, N·m (0 where the URDF gives none).
        velocity_rad_s: rated speed, rad/s.
    """

    name: str
    effort_nm: float
    velocity_rad_s: float

    @property
    def velocity_deg_s(self) -> float:
        """Rated speed, deg/s."""
        return math.degrees(self.velocity_rad_s)


@dataclass(frozen=True)
class ArmRating:
    """The rated speeds of the configured joints, in the configuration's joint order, and where they come from.

    Attributes:
        joints: one :class:`JointRating` per configured joint.
        source: the URDF file they were read from (for messages: "the rating of q0 in .../james_arm.urdf").
    """

    joints: tuple[JointRating, ...]
    source: str

    @property
    def velocity_deg_s(self) -> tuple[float, ...]:
        """Rated speed per joint, deg/s."""
        return tuple(j.velocity_deg_s for j in self.joints)

    def slowest(self) -> JointRating:
        """The joint with the lowest rated speed (the ceiling of a speed setting common to all joints)."""
        return min(self.joints, key=lambda j: j.velocity_rad_s)


def _number(joint: str, limit: ET.Element, key: str, source: str) -> float:
    raw = limit.get(key)
    if raw is None:
        return math.nan
    try:
        return float(raw)
    except ValueError:
        raise RatingError(f"{source}: joint {joint!r}: <limit {key}={raw!r}> is not a number") from None


def arm_rating(urdf: str | Path, names: Sequence[str]) -> ArmRating:
    """The rating of the joints ``names`` (in that order) from the URDF file ``urdf``.

    Raises :class:`RatingError` naming the file and the joint when a joint has no ``<limit>``, or its ``velocity``
    is missing, not finite or not positive (an arm without a rated speed cannot be checked), and
    :class:`MissingJointError` when the file cannot be read or has no such joint.
    """
    source = str(urdf)
    try:
        root = ET.parse(urdf).getroot()
    except (OSError, ET.ParseError) as exc:
        raise MissingJointError(f"cannot read the robot description {source}: {exc}") from None
    found = {j.get("name", ""): j for j in root.iter("joint")}
    out = []
    for name in names:
        joint = found.get(name)
        if joint is None:
            raise MissingJointError(f"{source}: no joint {name!r} (the configuration's robot.joints name it)")
        limit = joint.find("limit")
        if limit is None:
            raise RatingError(f"{source}: joint {name!r} has no <limit>, so no rated speed (<limit velocity>, rad/s)")
        velocity = _number(name, limit, "velocity", source)
        effort = _number(name, limit, "effort", source)
        if not (math.isfinite(velocity) and velocity > 0):
            raise RatingError(f"{source}: joint {name!r}: the rated speed <limit velocity> must be a positive number "
                              f"of rad/s, not {limit.get('velocity')!r}")
        out.append(JointRating(name, effort if math.isfinite(effort) else 0.0, velocity))
    return ArmRating(tuple(out), source)
