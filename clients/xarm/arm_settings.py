"""What the real arm is set up with, checked against what its controller reports
(``--arm FILE``, JSON; docs/xarm.md lists every field).

The tool matters most: with Studio's TCP still at the flange and the xArm Gripper
fitted, every pose the client reads and sends is the flange's, 172 mm above the
fingertips, and a box whose floor is 3 cm over the table lets the fingers 14 cm
into it. So the TCP offset and payload the controller reports must match the
tool named here before anything moves.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

#: TCP offset (x, y, z mm from the flange) and payload (kg) of the tools whose figures
#: UFACTORY publishes; any other tool must state its own (``tcp_offset_mm``, ``payload_kg``)
TOOL_PRESETS: dict[str, tuple[tuple[float, float, float], float]] = {
    "xarm": ((0.0, 0.0, 172.0), 0.82),
    "none": ((0.0, 0.0, 0.0), 0.0),
}
GRIPPER_TYPES = ("xarm", "g2", "bio_g2", "robotiq", "none")


@dataclass(frozen=True)
class ArmSettings:
    #: the gripper on the flange: xarm (the original xArm Gripper), g2 (xArm Gripper G2),
    #: bio_g2 (BIO Gripper G2), robotiq (2F-85/140), none
    gripper: str = "xarm"
    #: the gripper's own position units and speed (clients.xarm.grippers), where not the defaults
    gripper_settings: dict = field(default_factory=dict)
    #: the TCP offset and payload the controller must report (Studio: Settings > TCP);
    #: None takes the gripper's preset (TOOL_PRESETS), which exists for xarm and none only
    tcp_offset_mm: tuple[float, float, float] | None = None
    tcp_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    payload_kg: float | None = None
    tcp_tolerance_mm: float = 2.0
    tcp_tolerance_deg: float = 1.0
    payload_tolerance_kg: float = 0.15
    #: where each run starts, moved to in position mode (x, y, z m; roll, pitch, yaw deg,
    #: the base frame); None starts from wherever the arm stands (it must be in the box)
    start_pose: tuple[float, float, float, float, float, float] | None = None
    #: the speed of that move (m/s)
    start_speed: float = 0.05
    #: the arm's reach from its shoulder (joint 2's axis, ``shoulder_height_m`` above the
    #: base): a start pose beyond it is refused before anything moves
    reach_m: float = 0.70
    shoulder_height_m: float = 0.267
    #: set the controller's own reduced mode (TCP speed, TCP boundary = the safety box),
    #: fence and collision sensitivity from the safety limits at start, restored at exit
    controller_limits: bool = True
    collision_sensitivity: int = 3
    servo_rate_hz: float = 100.0
    #: a pose report older than this is refused (the report stream stalled)
    report_timeout_s: float = 0.25

    def __post_init__(self) -> None:
        if self.gripper not in GRIPPER_TYPES:
            raise ValueError(f"gripper must be one of {', '.join(GRIPPER_TYPES)}, got {self.gripper!r}")
        if not isinstance(self.gripper_settings, dict):
            raise ValueError(f"gripper_settings must be an object, got {self.gripper_settings!r}")
        for name, n in (("tcp_offset_mm", 3), ("tcp_rpy_deg", 3), ("start_pose", 6)):
            v = getattr(self, name)
            if v is None:
                continue
            if not (isinstance(v, (list, tuple)) and len(v) == n
                    and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
                raise ValueError(f"{name} must be {n} finite numbers, got {v!r}")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        if self.start_pose is not None and any(abs(a) > 360 for a in self.start_pose[3:]):
            raise ValueError(f"start_pose's roll, pitch, yaw are degrees within +-360, got {self.start_pose[3:]}")
        for name in ("tcp_tolerance_mm", "tcp_tolerance_deg", "payload_tolerance_kg", "start_speed", "reach_m",
                     "shoulder_height_m", "servo_rate_hz", "report_timeout_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.payload_kg is not None and not (isinstance(self.payload_kg, (int, float)) and 0 <= self.payload_kg):
            raise ValueError(f"payload_kg must be a number of kg, at least 0, got {self.payload_kg!r}")
        if not self.start_speed <= 0.25:
            raise ValueError(f"start_speed must be at most 0.25 m/s (the move to the start pose is slow on "
                             f"purpose), got {self.start_speed}")
        if not 50.0 <= self.servo_rate_hz <= 250.0:
            raise ValueError(f"servo_rate_hz must be within 50..250 Hz (the SDK expects about 100 Hz or more), "
                             f"got {self.servo_rate_hz}")
        if not (isinstance(self.collision_sensitivity, int) and 0 <= self.collision_sensitivity <= 5):
            raise ValueError(f"collision_sensitivity must be an integer 0..5, got {self.collision_sensitivity!r}")
        self.expected_tool()  # a tool without published figures must state its own, named here

    def expected_tool(self) -> tuple[tuple[float, float, float], float]:
        """(TCP offset in mm, payload in kg) the controller must report."""
        preset = TOOL_PRESETS.get(self.gripper)
        offset = self.tcp_offset_mm if self.tcp_offset_mm is not None else (preset[0] if preset else None)
        payload = self.payload_kg if self.payload_kg is not None else (preset[1] if preset else None)
        if offset is None or payload is None:
            missing = [n for n, v in (("tcp_offset_mm", offset), ("payload_kg", payload)) if v is None]
            raise ValueError(f"gripper {self.gripper!r} has no published TCP offset and payload here: set "
                             f"{' and '.join(missing)} in the arm settings (as configured in UFACTORY Studio)")
        return tuple(offset), float(payload)

    @classmethod
    def from_dict(cls, data: dict) -> "ArmSettings":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown arm setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**data)

    @classmethod
    def load(cls, path: str | None, **overrides) -> "ArmSettings":
        """The file's settings (if any), then ``overrides`` (those not None)."""
        data: dict = {}
        if path:
            try:
                data = json.loads(Path(path).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(f"--arm {path}: {exc}") from None
            if not isinstance(data, dict):
                raise ValueError(f"--arm {path}: expected a JSON object of settings")
        data.update({k: v for k, v in overrides.items() if v is not None})
        return cls.from_dict(data)

    def as_dict(self) -> dict:
        return asdict(self)
