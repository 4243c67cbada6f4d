"""The grippers xarm-python-sdk drives, behind one small interface.

Each maps the policy's command (-1 open .. 1 closed) to its own units and reads its
opening back as a fraction (0 closed .. 1 open), which is what the policy is fed.
None of their commands waits for the fingers (``wait=False``), and none waits for
the arm to stand still first (``wait_motion=False`` where the SDK has it): in servo
mode the arm never stands still. The streamer sends them from a thread of their
own, binarised with hysteresis and rate-limited (``clients.xarm.streamer``),
because each is a round trip over the tool's serial bus under the SDK's one
command lock.

Units (xarm-python-sdk 1.18): the xArm Gripper in pulses (``open`` 850 .. ``closed``
0), the xArm Gripper G2 in mm of opening (0..84), the BIO Gripper G2 in mm
(71..150), the Robotiq 2F in register counts (0 open .. 255 closed). The first BIO
gripper, which only opens and closes, is not driven here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

#: gripper types by the name the settings use
GRIPPERS: dict[str, type["Gripper"]] = {}


@dataclass
class Gripper:
    """``open``/``closed``: the gripper's own position units at either end."""

    open: float
    closed: float
    speed: float

    kind = ""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        GRIPPERS[cls.kind] = cls

    def target(self, command: float) -> float:
        """The position for a command in -1 open .. 1 closed."""
        closed = (min(1.0, max(-1.0, float(command))) + 1.0) / 2.0
        return self.open + closed * (self.closed - self.open)

    def opening(self, position: float) -> float:
        """Opening fraction, 0 closed .. 1 open, of a position read back."""
        return min(1.0, max(0.0, (float(position) - self.closed) / (self.open - self.closed)))

    # what the SDK is asked; ``check(name, code)`` raises on a non-zero code
    def setup(self, api: Any, check: Callable[[str, int], None]) -> None:
        raise NotImplementedError

    def command(self, api: Any, command: float, check: Callable[[str, int], None]) -> None:
        raise NotImplementedError

    def position(self, api: Any, check: Callable[[str, int], None]) -> float:
        raise NotImplementedError


def _code(ret) -> int:
    """The return code of a call that answers ``code`` or ``(code, ...)``."""
    return int(ret[0] if isinstance(ret, (tuple, list)) else ret)


def _value(name: str, ret, check) -> float:
    """The value of a ``(code, value)`` read; some reads answer a bare code on a fault."""
    if not isinstance(ret, (tuple, list)):
        check(name, int(ret) or 11)
    check(name, int(ret[0]))
    if ret[1] is None:
        raise RuntimeError(f"{name} returned no position; check the gripper's cable and baud rate")
    return float(ret[1])


class XArmGripper(Gripper):
    kind = "xarm"

    def __init__(self, open: float = 850.0, closed: float = 0.0, speed: float = 3000.0):
        super().__init__(open, closed, speed)

    def setup(self, api, check) -> None:
        # after a power cycle the gripper takes no position command before these
        check("set_gripper_mode(0)", api.set_gripper_mode(0))
        check("set_gripper_enable", api.set_gripper_enable(True))
        check("set_gripper_speed", api.set_gripper_speed(self.speed))

    def command(self, api, command, check) -> None:
        check("set_gripper_position",
              api.set_gripper_position(self.target(command), wait=False, wait_motion=False))

    def position(self, api, check) -> float:
        return _value("get_gripper_position", api.get_gripper_position(), check)


class XArmGripperG2(Gripper):
    kind = "g2"

    def __init__(self, open: float = 84.0, closed: float = 0.0, speed: float = 100.0, force: float = 50.0):
        super().__init__(open, closed, speed)
        self.force = force

    def setup(self, api, check) -> None:
        check("set_gripper_enable", api.set_gripper_enable(True))

    def command(self, api, command, check) -> None:
        check("set_gripper_g2_position", api.set_gripper_g2_position(
            self.target(command), speed=self.speed, force=self.force, wait=False, wait_motion=False))

    def position(self, api, check) -> float:
        return _value("get_gripper_g2_position", api.get_gripper_g2_position(), check)


class BioGripperG2(Gripper):
    kind = "bio_g2"

    def __init__(self, open: float = 150.0, closed: float = 71.0, speed: float = 2000.0, force: float = 100.0):
        super().__init__(open, closed, speed)
        self.force = force

    def setup(self, api, check) -> None:
        check("set_bio_gripper_enable", _code(api.set_bio_gripper_enable(True, wait=True)))

    def command(self, api, command, check) -> None:
        check("set_bio_gripper_g2_position", _code(api.set_bio_gripper_g2_position(
            self.target(command), speed=self.speed, force=self.force, wait=False, wait_motion=False)))

    def position(self, api, check) -> float:
        return _value("get_bio_gripper_g2_position", api.get_bio_gripper_g2_position(), check)


class RobotiqGripper(Gripper):
    kind = "robotiq"

    def __init__(self, open: float = 0.0, closed: float = 255.0, speed: float = 255.0, force: float = 255.0):
        super().__init__(open, closed, speed)
        self.force = force

    def setup(self, api, check) -> None:
        check("robotiq_reset", _code(api.robotiq_reset()))
        check("robotiq_set_activate", _code(api.robotiq_set_activate(wait=True)))

    def command(self, api, command, check) -> None:
        check("robotiq_set_position", _code(api.robotiq_set_position(
            int(round(self.target(command))), speed=int(self.speed), force=int(self.force), wait=False)))

    def position(self, api, check) -> float:
        check("robotiq_get_status", _code(api.robotiq_get_status()))
        status = getattr(api, "robotiq_status", None) or {}
        if "gPO" not in status:
            raise RuntimeError("robotiq_get_status gave no position (gPO); check the gripper's cable and baud rate")
        return float(status["gPO"])


def make_gripper(kind: str, **settings) -> Gripper:
    """A gripper by type (``xarm``, ``g2``, ``bio_g2``, ``robotiq``); ``settings`` override
    its ``open``/``closed``/``speed``/``force``."""
    if kind not in GRIPPERS:
        raise ValueError(f"gripper type {kind!r} is not one of {', '.join(sorted(GRIPPERS))} (or none)")
    return GRIPPERS[kind](**settings)
