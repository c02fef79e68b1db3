"""Typed configuration of the robot and the daemon, James's defaults, TOML loading with strict validation.

One place holds every tunable number. Each section is a frozen dataclass with documented defaults; a TOML file
overrides any subset of them (``jamesd --config FILE``). Unknown keys, wrong types and out-of-range values are
rejected with a :class:`ConfigError` naming the offending key (e.g. ``clik.k_bar``).

Angles in the configuration are in degrees, lengths in metres, times in seconds unless the name says ``_ms``.

Two angle conventions exist (see ``docs/model.md``):

* the **model** joint angle ``q`` (deg): the convention of the URDF and of the paper's Table I;
* the **board** angle (deg): what the motor boards' user degrees are, ``board = sign * q + offset``.
  Encoder ticks then follow the controlboard rule ``ticks = (board + zero) * encoder``.

The sign/offset defaults below are chosen so that Table I, mapped, lies inside the firmware limits of
``james_arm2.ini``. **They must be confirmed against the real robot's calibration before first power-up.**

Any number of joints: the defaults are James's four, and ``[[robot.joints]]`` tables override them joint by joint
when there are four of them; a file with another count describes another arm and must give every key of every joint
table (``examples/arm7/config.toml``: a 7-joint arm on 4 boards).

File paths in a configuration file (``robot.urdf``, ``planner.weights``, ``zenoh.config_file``) may be absolute or
relative; relative ones are relative to the directory of the configuration file that names them, so that
``jamesd --config examples/arm7/config.toml`` works from any working directory.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from jamesd.model import URDF_PATH
from jamesd.model.rating import ArmRating, MissingJointError, RatingError, arm_rating


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range; the message names the key."""


@dataclass(frozen=True)
class PidGains:
    """Position PID of one motor channel, in the firmware's integer units (``james_arm.ini`` [PIDS] order).

    ``kp``/``kd``/``ki`` are multiplied into the tick error and right-shifted by ``scale`` (kr);
    ``ilim`` bounds the integral and ``tlim`` the PWM output (1333 = 100 % duty); ``offset`` is added to it.
    """

    kp: int = 32
    kd: int = 128
    ki: int = 1
    ilim: int = 1333
    tlim: int = 1333
    scale: int = 4
    offset: int = 0


@dataclass(frozen=True)
class JointConfig:
    """One arm joint: where it lives on the bus, how its encoder counts, and its limits.

    Every field except ``pid`` is required when a configuration describes an arm with another number of joints
    than James's four (no James default then applies).

    Attributes:
        name: joint name in the URDF (James: ``q0`` .. ``q3``).
        board: CAN address of the motor board (1..15).
        channel: motor channel on that board (0 or 1; bit 7 of data[0]).
        encoder: encoder factor, ticks per board degree (``Encoder`` in james_arm.ini).
        zero: controlboard zero, board degrees (``Zeros``): ``ticks = (board_deg + zero) * encoder``.
        sign: +1 or -1 in ``board_deg = sign * q + offset``.
        offset: board degrees at model q = 0.
        q_min, q_max: joint range in model degrees (James: the paper's Table I).
        fw_min, fw_max: firmware limits in board degrees (james_arm2.ini ``Min``/``Max``).
        pid: the board's position PID for this channel.
    """

    name: str
    board: int
    channel: int
    encoder: float
    zero: float
    sign: int
    offset: float
    q_min: float
    q_max: float
    fw_min: float
    fw_max: float
    pid: PidGains = field(default_factory=PidGains)

    def board_deg(self, q_deg: float) -> float:
        """Model angle (deg) -> board angle (deg)."""
        return self.sign * q_deg + self.offset

    def model_deg(self, board_deg: float) -> float:
        """Board angle (deg) -> model angle (deg)."""
        return (board_deg - self.offset) * self.sign

    def ticks(self, q_deg: float) -> float:
        """Model angle (deg) -> encoder ticks (float; round at the wire)."""
        return (self.board_deg(q_deg) + self.zero) * self.encoder

    def q_from_ticks(self, ticks: float) -> float:
        """Encoder ticks -> model angle (deg)."""
        return self.model_deg(ticks / self.encoder - self.zero)


def _james_joints() -> tuple[JointConfig, ...]:
    # Board map, encoders, zeros and firmware limits: james_arm2.ini (facts §6). PIDs: james_arm.ini [PIDS]
    # (j0-2: ki 1, j3: ki 4). Limits q_min/q_max: the paper's Table I. sign/offset: see the module docstring.
    return (
        JointConfig("q0", board=11, channel=0, encoder=1261.52, zero=0.0, sign=-1, offset=-30.0,
                    q_min=-10.0, q_max=150.0, fw_min=-210.0, fw_max=0.0, pid=PidGains(ki=1)),
        JointConfig("q1", board=11, channel=1, encoder=2523.04, zero=0.0, sign=+1, offset=45.0,
                    q_min=-140.0, q_max=100.0, fw_min=-99.0, fw_max=150.0, pid=PidGains(ki=1)),
        JointConfig("q2", board=12, channel=0, encoder=676.91, zero=0.0, sign=-1, offset=25.0,
                    q_min=-115.0, q_max=30.0, fw_min=-15.0, fw_max=150.0, pid=PidGains(ki=1)),
        JointConfig("q3", board=12, channel=1, encoder=3358.72, zero=0.0, sign=-1, offset=-10.0,
                    q_min=0.0, q_max=100.0, fw_min=-120.0, fw_max=0.0, pid=PidGains(ki=4)),
    )


@dataclass(frozen=True)
class RobotConfig:
    """The arm: joints, firmware expectations and the emulator's start posture.

    Attributes:
        joints: the used joints, any number n >= 1, in the daemon's order (the order of every per-joint list:
            ``start_q_deg``, the state's ``q``/``qd``/``qd_cmd``). James: q0..q3 (Table I order = board joint order).
        pc_address: the PC's CAN address (``CanMyAddress``).
        firmware: expected board firmware generation: ``auto`` (fingerprint), ``g1`` or ``g2``.
        vel_shift: VELOCITY_MOVE fixed-point shift (``[VELOCITY] Shifts``, default 4).
        start_q_deg: the emulator's documented start posture, model degrees, one per joint (inside the limits, not
            singular).
        position_source_boards: boards whose POSITION broadcast another board's firmware listens to (the
            VERSION 0x0113 shoulder decoupling on board 12 reads board 11's): it stays on, also after close. Each
            must carry a joint; ``[]`` for an arm without such firmware.
        urdf: the arm's URDF file; empty = the packaged ``jamesd/model/james_arm.urdf``. After changing a joint's
            sign/offset or limits, regenerate one with ``python -m jamesd.model.build --config FILE --output
            FILE.urdf`` and name it here, absolute or relative to the configuration file's directory (the
            kinematics refuses a URDF that does not match; docs/model.md).
        hand_frame: the URDF frame (link) whose origin is the hand position x, the CLIK's end effector (m).
        closed_form: the closed-form FK the URDF is checked against at start-up: ``james`` (James's armFeedfwdModel
            through the joints' sign/offset; needs James's 4 joints) or ``""`` (none: another arm, whose URDF
            is then the only model; docs/model.md).
        drives: the emulator's motor models: ``james`` (James's shoulder motor on the first two joints, the small
            motor on the others, docs/emulator.md) or ``urdf`` (one DC motor per joint sized from the URDF's
            ``<limit effort velocity>``: stall torque = effort, no-load speed = 2 x velocity).
    """

    joints: tuple[JointConfig, ...] = field(default_factory=_james_joints)
    pc_address: int = 0
    firmware: str = "auto"
    vel_shift: int = 4
    start_q_deg: tuple[float, ...] = (30.0, -20.0, -30.0, 80.0)  # sigma_min(J) = 0.126 m/rad, docs/model.md
    position_source_boards: tuple[int, ...] = (11,)
    urdf: str = ""
    hand_frame: str = "hand"
    closed_form: str = "james"
    drives: str = "james"

    @property
    def n(self) -> int:
        """The number of joints."""
        return len(self.joints)

    @property
    def q_min(self) -> tuple[float, ...]:
        """Lower joint limits, model degrees."""
        return tuple(j.q_min for j in self.joints)

    @property
    def q_max(self) -> tuple[float, ...]:
        """Upper joint limits, model degrees."""
        return tuple(j.q_max for j in self.joints)

    @property
    def boards(self) -> tuple[int, ...]:
        """The CAN addresses of the boards that carry the joints, in first-seen order."""
        return tuple(dict.fromkeys(j.board for j in self.joints))


@dataclass(frozen=True)
class CLIKConfig:
    """Closed-loop inverse kinematics (paper section IV).

    Attributes:
        k_bar: maximum damping k̄ of the DLS inverse, eq. (7) (m^2 units of J J^T).
        sigma_bar: singular-value threshold σ̄ below which damping starts, eq. (7) (m/rad).
        ke: integral gain K_e of the PI regulator, eq. (9)-(10) (1/s^2).
        tau_e: time constant τ_e of the regulator's zero (s); proportional gain is ke*tau_e (1/s).
        integral_limit_m: bound on each component of ∫e dt (m·s), anti-windup.
        null_gain: gain of the null-space joint-limit-avoidance velocity (1/s).
        integral_zone_m: ∫e dt accumulates only while |e| is below this (m), anti-windup for large steps and
            unreachable references.
        null_projector: ``exact`` (project qdot_a onto ker J) or ``damped`` (the paper's literal I − J_DLS J,
            which leaks qdot_a into the hand motion while k² > 0); see docs/clik.md.
    """

    k_bar: float = 0.10
    sigma_bar: float = 0.20
    ke: float = 0.5
    tau_e: float = 30.0
    integral_limit_m: float = 0.02
    null_gain: float = 0.5
    integral_zone_m: float = 0.02
    null_projector: str = "exact"


@dataclass(frozen=True)
class SafetyConfig:
    """The last layer before the wire.

    The arm's rating, each joint's rated speed, is not set here: it is a property of the arm, its URDF's
    ``<limit velocity>`` (``robot.urdf``; James: 25 °/s, :mod:`jamesd.model.rating`). Neither speed below may
    exceed it unless ``allow_beyond_rating`` is set.

    Attributes:
        qd_max_deg_s: joint-velocity saturation (deg/s); never above ``qd_limit_deg_s`` nor the arm's rating.
        qd_limit_deg_s: a ceiling for ``qd_max_deg_s`` (deg/s; paper: ±25 deg/s), itself within the rating.
        limit_margin_deg: distance from a joint limit (deg) within which the command decelerates.
        feedback_timeout_periods: broadcast periods without feedback from a board before a fault.
        allow_beyond_rating: let ``qd_max_deg_s``/``qd_limit_deg_s`` exceed the arm's rating (experiments only:
            the daemon then warns at start-up and says so in every state message, ``beyond_rating``).
    """

    qd_max_deg_s: float = 25.0
    qd_limit_deg_s: float = 25.0
    limit_margin_deg: float = 5.0
    feedback_timeout_periods: int = 3
    allow_beyond_rating: bool = False


@dataclass(frozen=True)
class PlannerConfig:
    """The planner: how the reference toward the target is made (docs/planner.md).

    Attributes:
        kind: ``cartesian``: the paper's receding-horizon neural planner in Cartesian space (``weights``) and CLIK;
            ``joint``: the joint-space neural planner of the paper's Remark 4 (``joint_weights``), no CLIK;
            ``ik``: a goal posture by inverse kinematics (the one that needs the smallest largest joint motion)
            and a straight joint-space move to it, the slowest joint at the speed bound (``ik_*``), no CLIK.
        weights: the ``cartesian`` planner's weights file (.npz); empty = the packaged default (``reach_rh.npz``).
        joint_weights: the ``joint`` planner's weights file (.npz); empty = the packaged ``joint_reach_rh.npz``.
        resync_distance_m: re-sync the Cartesian reference to the measured hand when they are farther apart (m).
        allow_uncertified: run weights whose certificate fails the acceptance limits of weights/README.md, or
            that have none (experiments only; the default refuses them at start-up).
        ik_accel_deg_s2: the ``ik`` move's acceleration bound, per joint (deg/s²).
        ik_jerk_deg_s3: its jerk bound, per joint (deg/s³).
        ik_evaluations_per_tick: kinematics evaluations of the goal-posture search per tick (its work bound).
        ik_feedback: the ``ik`` move's gain on the planned minus the measured posture (1/s).
        target_window_s: the target's velocity is the slope of its samples of the last this many seconds (s).
        target_jump_m: a target sample this far from where the previous ones predicted it is a new target (m).
        target_timeout_s: without a new target sample for this long the target is taken as still (s).
        target_speed_max_m_s: the target's estimated speed is capped at this (m/s).
    """

    kind: str = "cartesian"
    weights: str = ""
    joint_weights: str = ""
    resync_distance_m: float = 0.05
    allow_uncertified: bool = False
    ik_accel_deg_s2: float = 400.0
    ik_jerk_deg_s3: float = 4000.0
    ik_evaluations_per_tick: int = 2
    ik_feedback: float = 5.0
    target_window_s: float = 0.25
    target_jump_m: float = 0.02
    target_timeout_s: float = 0.25
    target_speed_max_m_s: float = 0.2


PLANNER_KINDS = ("cartesian", "joint", "ik")


@dataclass(frozen=True)
class LoopConfig:
    """The fixed-rate loop.

    Attributes:
        period_ms: control period (ms), 5..20, dividing the planner weights' step dt (5, 10 or 20 with the
            packaged weights).
        realtime: try SCHED_FIFO, mlockall and gc.freeze after start-up (a warning when not permitted).
        rt_priority: SCHED_FIFO priority (1..99).
        status_interval_s: interval of the one-line status on the console (s); 0 disables it.
        reference_band_deg: the joint reference sent to the boards (the integral of the safe command, base of
            POSITION_MOVE) stays within this distance of the measured angle (deg); see docs/operation.md.
        fault_linger_s: after a fault, the stopped daemon keeps publishing its state this long before exiting (s).
        max_stall_periods: the longest time between two ticks, in loop periods (a loop stall: the process was not
            scheduled, a long pause); beyond it the arm is stopped as on a fault (the feedback watchdog cannot see
            a stall: feedback is fresh again as soon as the loop runs). At least 2 (one skipped period).
    """

    period_ms: float = 10.0
    realtime: bool = True
    rt_priority: int = 80
    status_interval_s: float = 1.0
    reference_band_deg: float = 0.2
    fault_linger_s: float = 0.5
    max_stall_periods: float = 3.0


@dataclass(frozen=True)
class CanConfig:
    """The CAN bus and the board driver.

    Attributes:
        interface: python-can interface name (``socketcan``, ``pcan``, ``virtual``, ...).
        channel: python-can channel (``can0``, ...).
        bitrate: bit rate (bit/s); James's boards are hard-wired to 1 Mbit/s.
        command_mode: ``auto`` (position streaming on G1, velocity on G2), ``position`` or ``velocity``.
        lookahead_s: position-streaming look-ahead T_look (s): POSITION_MOVE goes to q + qdot*T_look.
        vel_timeout_ms: G2 velocity watchdog SET_VEL_TIMEOUT (ms).
        reply_timeout_s: how long a GET request waits for its reply (s).
        accel_deg_s2: VELOCITY_MOVE acceleration (board deg/s²): velocity commands and the zero-velocity stop.
        stop_settle_s: stop: time the zero-velocity command gets to settle before the boards go idle (s).
        bringup_retries: attempts of each bring-up request before the board is declared silent.
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    command_mode: str = "auto"
    lookahead_s: float = 0.02
    vel_timeout_ms: int = 50
    reply_timeout_s: float = 0.02
    accel_deg_s2: float = 200.0
    stop_settle_s: float = 0.3
    bringup_retries: int = 3


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh session and key expressions (see docs/zenoh.md).

    Attributes:
        mode: ``peer`` or ``client``.
        listen: endpoints to listen on (default loopback only).
        connect: endpoints to connect to (routers, other peers).
        config_file: a Zenoh JSON5 configuration file; when set it is the base and decides where jamesd listens:
            ``connect`` and ``listen`` endpoints are added to the file's, but only those given explicitly
            (``--zenoh-listen``, a ``listen`` key next to ``config_file``): the default loopback listener is not.
        prefix: key prefix; the daemon uses PREFIX/target, PREFIX/state, PREFIX/command.
        state_decimation: publish the state every Nth tick.
        multicast_scouting: Zenoh multicast scouting (off by default: no traffic beyond the endpoints).
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    config_file: str = ""
    prefix: str = "james/arm"
    state_decimation: int = 1
    multicast_scouting: bool = False


@dataclass(frozen=True)
class Config:
    """Everything jamesd reads at start-up."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    clik: CLIKConfig = field(default_factory=CLIKConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    can: CanConfig = field(default_factory=CanConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)


# --------------------------------------------------------------------------------------------------------------
# Validation

RATING_TOLERANCE_DEG_S = 1e-9  # the rating read back from rad/s: 25 deg/s -> 0.4363... rad/s -> 25 deg/s


def _rating(cfg: Config) -> ArmRating | None:
    """The configured joints' rating from the configured URDF; ConfigError naming ``robot.urdf`` when a joint's
    rating is unusable. None when the file is unreadable or lacks a configured joint: then there is no arm to rate,
    and the kinematics refuses the configuration at start-up with its own message."""
    try:
        return arm_rating(cfg.robot.urdf or URDF_PATH, [j.name for j in cfg.robot.joints])
    except MissingJointError:
        return None
    except RatingError as exc:
        raise ConfigError(f"robot.urdf: {exc}") from None


def beyond_rating(cfg: Config) -> str | None:
    """With ``safety.allow_beyond_rating``: what exceeds the arm's rating, for the start-up warning; else None.

    The commanded joint speed is ``min(qd_max_deg_s, qd_limit_deg_s)``; None when it is within every joint's
    rating (then the override changes nothing).
    """
    s = cfg.safety
    speed = min(s.qd_max_deg_s, s.qd_limit_deg_s)
    rating = _rating(cfg)
    if rating is None:
        return None
    over = [j for j in rating.joints if speed > j.velocity_deg_s + RATING_TOLERANCE_DEG_S]
    if not over:
        return None
    names = ", ".join(f"{j.name} {j.velocity_deg_s:g}" for j in over)
    return (f"joint speeds up to {speed:g} deg/s, beyond the arm's rating (deg/s: {names}; <limit velocity> in "
            f"{rating.source}): [safety] allow_beyond_rating = true")


CHANNEL_EXAMPLES: dict[str, str] = {
    "udp_multicast": "239.74.163.2 (python-can's IPv4 group) or ff15:7079:7468:6f6e:6465:6d6f:6d63:6173",
    "pcan": "PCAN_USBBUS1", "kvaser": "0", "ixxat": "0", "vector": "0", "gs_usb": "0", "nican": "CAN0",
    "slcan": "/dev/ttyACM0", "serial": "/dev/ttyUSB0", "robotell": "/dev/ttyUSB0", "seeedstudio": "/dev/ttyUSB0",
}
"""python-can interfaces whose channel is not a SocketCAN name, with an example channel of each (for the error)."""


def channel_problem(interface: str, channel: str) -> str | None:
    """What is wrong with this python-can interface/channel pair, in the user's words (None: nothing we know of).

    The default channel ``can0`` is SocketCAN's; with another interface it means ``--can-channel`` was forgotten
    (python-can would fail later with an unrelated error, e.g. a DNS lookup of ``can0`` for udp_multicast).
    """
    example = CHANNEL_EXAMPLES.get(interface)
    if example is None:
        return None
    what = f"--can-interface {interface} needs its channel: --can-channel CH (or [can] channel), e.g. {example}"
    if channel in ("", "can0"):
        return f"{what}; {channel or 'an empty channel'!r} is not one (can0 is a SocketCAN interface name)"
    if interface == "udp_multicast":
        import ipaddress

        try:
            multicast = ipaddress.ip_address(channel).is_multicast
        except ValueError:
            multicast = False
        if not multicast:
            return f"{what}; {channel!r} is not an IP multicast group address"
    return None


def validate(cfg: Config) -> Config:
    """Check ranges and cross-field consistency; raise ConfigError naming the key. Returns ``cfg``."""
    r = cfg.robot
    n = len(r.joints)
    if n < 1:
        raise ConfigError("robot.joints: the arm needs at least one joint")
    if len(r.start_q_deg) != n:
        raise ConfigError(f"robot.start_q_deg: needs one angle per joint ({n}), got {len(r.start_q_deg)}")
    names = [j.name for j in r.joints]
    if len(set(names)) != n or not all(names):
        raise ConfigError(f"robot.joints: joint names must be distinct and non-empty, not {names}")
    if not r.hand_frame:
        raise ConfigError("robot.hand_frame: must name the URDF's hand frame")
    if r.closed_form not in ("james", ""):
        raise ConfigError(f"robot.closed_form: must be james or \"\" (none), not {r.closed_form!r}")
    if r.closed_form == "james" and n != 4:
        raise ConfigError(f"robot.closed_form: 'james' checks James's 4-joint arm, this arm has {n} joints; "
                          "set closed_form = \"\" for another arm")
    if r.drives not in ("james", "urdf"):
        raise ConfigError(f"robot.drives: must be james or urdf, not {r.drives!r}")
    if r.firmware not in ("auto", "g1", "g2"):
        raise ConfigError(f"robot.firmware: must be auto, g1 or g2, not {r.firmware!r}")
    if not 0 <= r.vel_shift <= 16:
        raise ConfigError(f"robot.vel_shift: must be 0..16, not {r.vel_shift}")
    if not 0 <= r.pc_address <= 15:
        raise ConfigError(f"robot.pc_address: must be 0..15, not {r.pc_address}")
    for i, j in enumerate(r.joints):
        key = f"robot.joints[{i}]"
        if not 1 <= j.board <= 15 or j.board == r.pc_address:
            raise ConfigError(f"{key}.board: must be 1..15 and differ from the PC address, not {j.board}")
        if j.channel not in (0, 1):
            raise ConfigError(f"{key}.channel: must be 0 or 1, not {j.channel}")
        if j.sign not in (-1, 1):
            raise ConfigError(f"{key}.sign: must be +1 or -1, not {j.sign}")
        if not (math.isfinite(j.encoder) and j.encoder > 0):
            raise ConfigError(f"{key}.encoder: must be a positive number of ticks/deg, not {j.encoder}")
        if not j.q_min < j.q_max:
            raise ConfigError(f"{key}.q_min/q_max: q_min ({j.q_min}) must be below q_max ({j.q_max})")
        lo, hi = sorted((j.board_deg(j.q_min), j.board_deg(j.q_max)))
        if lo < j.fw_min or hi > j.fw_max:
            raise ConfigError(
                f"{key}: limits [{j.q_min}, {j.q_max}] deg map to board [{lo:g}, {hi:g}] deg, outside the "
                f"firmware limits [{j.fw_min:g}, {j.fw_max:g}] (robot.joints[{i}].q_min/q_max/sign/offset)")
        if not j.q_min <= r.start_q_deg[i] <= j.q_max:
            raise ConfigError(f"robot.start_q_deg[{i}]: {r.start_q_deg[i]} is outside [{j.q_min}, {j.q_max}]")
    pairs = [(j.board, j.channel) for j in r.joints]
    if len(set(pairs)) != len(pairs):
        raise ConfigError("robot.joints: two joints share a board channel")
    s = cfg.safety
    rating = _rating(cfg)
    for key in ("qd_max_deg_s", "qd_limit_deg_s"):
        value = getattr(s, key)
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"safety.{key}: must be a positive number of deg/s, not {value}")
        if rating is None or s.allow_beyond_rating:
            continue
        slow = rating.slowest()
        if value > slow.velocity_deg_s + RATING_TOLERANCE_DEG_S:
            raise ConfigError(
                f"safety.{key} = {value:g} deg/s is above the arm's rating, {slow.velocity_deg_s:g} deg/s (joint "
                f"{slow.name}: <limit velocity=\"{slow.velocity_rad_s:.6g}\"> rad/s in {rating.source}). The rating is "
                "a property of the arm, not a setting: stay within it, or set [safety] allow_beyond_rating = true "
                "(experiments only)")
    if not s.qd_max_deg_s <= s.qd_limit_deg_s:
        raise ConfigError(f"safety.qd_max_deg_s: must be in (0, {s.qd_limit_deg_s:g}] (safety.qd_limit_deg_s), not "
                          f"{s.qd_max_deg_s:g}" + (": raise safety.qd_limit_deg_s with it" if s.allow_beyond_rating
                                                   else ""))
    if s.limit_margin_deg < 0:
        raise ConfigError("safety.limit_margin_deg: must be >= 0")
    if s.feedback_timeout_periods < 1:
        raise ConfigError("safety.feedback_timeout_periods: must be >= 1")
    c = cfg.clik
    for name in ("k_bar", "sigma_bar", "ke", "tau_e", "integral_limit_m", "integral_zone_m"):
        if not getattr(c, name) > 0:
            raise ConfigError(f"clik.{name}: must be > 0")
    if c.null_gain < 0:
        raise ConfigError("clik.null_gain: must be >= 0")
    if c.null_projector not in ("exact", "damped"):
        raise ConfigError(f"clik.null_projector: must be exact or damped, not {c.null_projector!r}")
    _validate_planner(cfg.planner)
    lp = cfg.loop
    if not 5.0 <= lp.period_ms <= 20.0:
        raise ConfigError(f"loop.period_ms: must be within 5..20 ms, not {lp.period_ms}")
    if not 1 <= lp.rt_priority <= 99:
        raise ConfigError(f"loop.rt_priority: must be 1..99, not {lp.rt_priority}")
    if lp.status_interval_s < 0:
        raise ConfigError("loop.status_interval_s: must be >= 0 (0 disables the status line)")
    if not 0.0 <= lp.reference_band_deg <= 10.0:
        raise ConfigError(f"loop.reference_band_deg: must be within 0..10 deg, not {lp.reference_band_deg}")
    if not 0.0 <= lp.fault_linger_s <= 10.0:
        raise ConfigError(f"loop.fault_linger_s: must be within 0..10 s, not {lp.fault_linger_s}")
    if not 2.0 <= lp.max_stall_periods <= 1000.0:
        raise ConfigError(f"loop.max_stall_periods: must be within 2..1000 loop periods, not {lp.max_stall_periods}")
    cn = cfg.can
    problem = channel_problem(cn.interface, cn.channel)
    if problem is not None:
        raise ConfigError(problem)
    if cn.command_mode not in ("auto", "position", "velocity"):
        raise ConfigError(f"can.command_mode: must be auto, position or velocity, not {cn.command_mode!r}")
    if cn.lookahead_s <= 0 or cn.reply_timeout_s <= 0 or cn.vel_timeout_ms <= 0:
        raise ConfigError("can.lookahead_s/reply_timeout_s/vel_timeout_ms: must be > 0")
    if cn.accel_deg_s2 <= 0 or cn.stop_settle_s < 0 or cn.bringup_retries < 1:
        raise ConfigError("can.accel_deg_s2 must be > 0, can.stop_settle_s >= 0, can.bringup_retries >= 1")
    for b in r.position_source_boards:
        if b not in r.boards:
            raise ConfigError(f"robot.position_source_boards: board {b} carries no joint (boards: "
                              f"{', '.join(str(a) for a in r.boards)})")
    z = cfg.zenoh
    if z.mode not in ("peer", "client"):
        raise ConfigError(f"zenoh.mode: must be peer or client, not {z.mode!r}")
    if z.state_decimation < 1:
        raise ConfigError("zenoh.state_decimation: must be >= 1")
    if not z.prefix or z.prefix.startswith("/") or z.prefix.endswith("/"):
        raise ConfigError(f"zenoh.prefix: not a valid key prefix: {z.prefix!r}")
    return cfg


def _validate_planner(p: PlannerConfig) -> None:
    if p.kind not in PLANNER_KINDS:
        raise ConfigError(f"planner.kind: must be one of {', '.join(PLANNER_KINDS)}, not {p.kind!r}")
    for name in ("resync_distance_m", "ik_accel_deg_s2", "ik_jerk_deg_s3", "target_window_s", "target_jump_m",
                 "target_timeout_s", "target_speed_max_m_s"):
        if not getattr(p, name) > 0:
            raise ConfigError(f"planner.{name}: must be > 0")
    if p.ik_feedback < 0:
        raise ConfigError("planner.ik_feedback: must be >= 0")
    if not 1 <= p.ik_evaluations_per_tick <= 50:
        raise ConfigError(f"planner.ik_evaluations_per_tick: must be 1..50, not {p.ik_evaluations_per_tick}")


# --------------------------------------------------------------------------------------------------------------
# TOML -> dataclasses, strictly

def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table")
        return _build(tp, value, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected an array")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{key}: expected {len(args)} elements, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(args, value, strict=True)))
    if origin in (typing.Union, types.UnionType):
        for a in typing.get_args(tp):
            try:
                return _coerce(value, a, key)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: {value!r} has the wrong type")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, not {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, not {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, not {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, not {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, not {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {tp!r}")


def _build(cls: type, table: dict[str, Any], prefix: str, base: Any = None) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in table:
        if k not in names:
            where = f"{prefix}.{k}" if prefix else k
            raise ConfigError(f"{where}: unknown key (known: {', '.join(sorted(names))})")
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in table:
            continue
        key = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        sub_base = getattr(base, f.name) if base is not None else None
        if dataclasses.is_dataclass(tp) and isinstance(table[f.name], dict):
            kwargs[f.name] = _build(tp, table[f.name], key, sub_base)
        elif (f.name == "joints" and cls is RobotConfig and isinstance(table[f.name], list)):
            kwargs[f.name] = _merge_joints(table[f.name], key, sub_base or _james_joints())
        else:
            kwargs[f.name] = _coerce(table[f.name], tp, key)
    if base is not None:
        return dataclasses.replace(base, **kwargs)
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a required field is missing
        raise ConfigError(f"{prefix}: {exc}") from None


def _merge_joints(items: list[Any], key: str, base: tuple[JointConfig, ...]) -> tuple[JointConfig, ...]:
    """``[[robot.joints]]`` entries: with as many tables as ``base`` has joints (James's four by default), each
    overrides its joint's defaults (same order); with another count each table is a complete joint."""
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            raise ConfigError(f"{key}[{i}]: expected a table")
    if not items:
        raise ConfigError(f"{key}: the arm needs at least one joint table")
    if len(items) == len(base):
        return tuple(_build(JointConfig, item, f"{key}[{i}]", b) for i, (item, b) in enumerate(zip(items, base,
                                                                                                    strict=True)))
    required = [f.name for f in dataclasses.fields(JointConfig)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    for i, item in enumerate(items):
        missing = [k for k in required if k not in item]
        if missing:
            raise ConfigError(
                f"{key}[{i}].{missing[0]}: missing; a configuration with {len(items)} joints (James's defaults are "
                f"for {len(base)}) gives every key of each joint table: {', '.join(required)} (pid optional); "
                f"missing here: {', '.join(missing)}")
    return tuple(_build(JointConfig, item, f"{key}[{i}]") for i, item in enumerate(items))


# Configuration keys that name a file: a relative path is relative to the configuration file's directory.
PATH_KEYS = (("robot", "urdf"), ("planner", "weights"), ("planner", "joint_weights"), ("zenoh", "config_file"))


def _resolve_paths(table: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """A copy of ``table`` whose non-empty relative file paths (``PATH_KEYS``) are made absolute against
    ``base_dir``; values of the wrong type are left for the type check to name."""
    out = dict(table)
    for section, name in PATH_KEYS:
        sub = out.get(section)
        if isinstance(sub, dict) and isinstance(sub.get(name), str) and sub[name]:
            path = Path(sub[name]).expanduser()
            if not path.is_absolute():
                out[section] = {**sub, name: str((base_dir / path).resolve())}
    return out


def from_dict(table: dict[str, Any], base: Config | None = None, *, base_dir: str | Path | None = None) -> Config:
    """Build a validated Config from a nested dict (as read from TOML), on top of ``base`` (defaults).

    ``base_dir``: the directory relative file paths (``robot.urdf``, ``planner.weights``, ``zenoh.config_file``)
    are relative to (:func:`load` passes the file's); None leaves them relative to the working directory.
    """
    if base_dir is not None:
        table = _resolve_paths(table, Path(base_dir))
    z = table.get("zenoh")
    if isinstance(z, dict) and z.get("config_file") and "listen" not in z:
        # with a Zenoh file, jamesd listens only where the file says: the default loopback listener is not added
        table = {**table, "zenoh": {**z, "listen": []}}
    cfg = _build(Config, table, "", base or Config())
    return validate(cfg)


def load(path: str | Path | None = None, base: Config | None = None) -> Config:
    """Load and validate a TOML configuration file; ``None`` gives the validated defaults.

    Relative file paths in the file are relative to the file's directory (module docstring).
    """
    if path is None:
        return validate(base or Config())
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read configuration {p}: {exc.strerror}") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return from_dict(table, base, base_dir=p.absolute().parent)


def to_dict(cfg: Any) -> dict[str, Any]:
    """The configuration as plain data (for recordings and ``--print-config``)."""
    return dataclasses.asdict(cfg)
