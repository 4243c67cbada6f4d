"""The xArm servo stream's timing against a stand-in SDK that answers each call after a
realistic delay and keeps the SDK's one command lock per connection
(tests/helpers/xarm_api.py): the servo tick jitter while the gripper works, and how
soon the arm is stopped while a servo call blocks. Each is measured for the client's
three connections beside the baseline of every call on one connection.

    python benchmarks/xarm_timing.py [--seconds 10] [--servo-ms 2] [--gripper-ms 8]

Prints the CPU and the load average, one line per case, then the two figures issue 32
asks for: servo ticks within 20% of their period at p99 while the gripper works, and a
stop within chunk_deadline_s plus one servo period while a servo call blocks.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from helpers.xarm_api import FakeController, FakeXArmAPI, factory  # noqa: E402

from clients.xarm.arm_settings import ArmSettings  # noqa: E402
from clients.xarm.safety import SafetyLimits, Target  # noqa: E402
from clients.xarm.sdk import XArmSdkBackend  # noqa: E402
from clients.xarm.streamer import ServoStreamer  # noqa: E402

BOX = dict(workspace_min=(0.1, -0.3, 0.05), workspace_max=(0.6, 0.3, 0.5))


def one_connection(controller: FakeController):
    """The baseline: every role shares one connection, hence one command lock."""
    shared: list[FakeXArmAPI] = []

    def make(ip, report_type=None, enable_report=True, **kwargs):
        if not shared:
            shared.append(FakeXArmAPI(controller, ip, "servo", "real"))
        return shared[0]

    return make


def _backend(layout: str, controller: FakeController, limits: SafetyLimits) -> XArmSdkBackend:
    make = factory(controller) if layout == "three" else one_connection(controller)
    b = XArmSdkBackend("192.168.1.185", ArmSettings(controller_limits=False), limits=limits, api_factory=make)
    b.connect()
    b.enable()
    return b


def jitter(layout: str, seconds: float, servo_s: float, gripper_s: float) -> dict:
    """Servo tick intervals while the policy opens and closes the gripper every 0.5 s
    and the gripper's opening is read back, as in a run."""
    c = FakeController(default_delay=0.002, delays={"set_servo_cartesian": servo_s, "set_gripper_position": gripper_s,
                                                    "get_gripper_position": gripper_s})
    limits = SafetyLimits(**BOX, chunk_deadline_s=seconds + 5, target_deadline_s=5.0)
    b = _backend(layout, c, limits)
    st = ServoStreamer(b, limits, control_rate_hz=10.0)
    start = Target(b.state().pos, b.state().rot, -1.0)
    st.start(start)
    t0, k = time.monotonic(), 0
    try:
        while time.monotonic() - t0 < seconds:
            grip = 1.0 if (k // 5) % 2 else -1.0
            offset = 0.02 * np.sin(k / 10.0)
            st.set_target(Target(start.pos + [offset, 0.0, 0.0], start.rot, grip))
            st.chunk_arrived()
            b.state()  # the control loop's read: the gripper's opening every 0.2 s
            k += 1
            time.sleep(0.1)
    finally:
        st.stop("benchmark over")
        b.close()
    times = np.array([call[0] for call in c.of("set_servo_cartesian")])
    dev = np.abs(np.diff(times) - 1.0 / b.servo_rate_hz) * b.servo_rate_hz * 100.0
    return {"ticks": len(times), "gripper_commands": len(c.of("set_gripper_position")),
            "p50_pct": float(np.percentile(dev, 50)), "p99_pct": float(np.percentile(dev, 99)),
            "late_ticks": st.stats.late_ticks}


def stop_time(layout: str, block_s: float, deadline_s: float) -> dict:
    """Every servo call blocks ``block_s`` (a controller that stopped answering): the
    time from the last fresh chunk to the stop command leaving the client."""
    c = FakeController(default_delay=0.002, delays={"set_servo_cartesian": block_s})
    limits = SafetyLimits(**BOX, chunk_deadline_s=deadline_s, target_deadline_s=5.0)
    b = _backend(layout, c, limits)
    st = ServoStreamer(b, limits, control_rate_hz=10.0)
    start = Target(b.state().pos, b.state().rot, -1.0)
    st.start(start)
    st.set_target(Target(start.pos + [0.01, 0.0, 0.0], start.rot, -1.0))
    last_chunk = time.monotonic()
    st.chunk_arrived()
    deadline = time.monotonic() + deadline_s + 3 * block_s
    try:
        while c.stopped_at is None and time.monotonic() < deadline:
            st.set_target(Target(start.pos + [0.01, 0.0, 0.0], start.rot, -1.0))  # the loop lives, no chunk comes
            time.sleep(0.02)
    finally:
        st.stop("benchmark over")
        b.close()
    stop = next(call for call in c.of("set_state") if call[3] == (4,))
    return {"stop_after_last_chunk_ms": (stop[0] - last_chunk) * 1000.0, "over": stop[1]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each jitter run (default 10)")
    ap.add_argument("--servo-ms", type=float, default=2.0, help="stand-in reply time of a servo call (default 2)")
    ap.add_argument("--gripper-ms", type=float, default=8.0,
                    help="stand-in reply time of a gripper command or read, over the tool's bus (default 8)")
    ap.add_argument("--block-s", type=float, default=0.8, help="a blocked servo call's length (default 0.8)")
    ap.add_argument("--deadline-s", type=float, default=0.3, help="chunk_deadline_s of the stop case (default 0.3)")
    args = ap.parse_args(argv)
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor())
    print(f"cpu: {cpu}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"stand-in: servo call {args.servo_ms:g} ms, gripper command/read {args.gripper_ms:g} ms, other calls 2 ms")
    res = {}
    for layout in ("one", "three"):
        j = jitter(layout, args.seconds, args.servo_ms / 1000.0, args.gripper_ms / 1000.0)
        s = stop_time(layout, args.block_s, args.deadline_s)
        res[layout] = (j, s)
        print(f"{layout} connection(s): servo ticks {j['ticks']}, gripper commands {j['gripper_commands']}, tick "
              f"deviation p50 {j['p50_pct']:.1f}% p99 {j['p99_pct']:.1f}% of the 10 ms period; stop "
              f"{s['stop_after_last_chunk_ms']:.0f} ms after the last chunk (over the {s['over']} connection)")
    j, s = res["three"]
    bound = args.deadline_s * 1000.0 + 10.0
    print(f"xarm timing: servo_p99_pct={j['p99_pct']:.1f} (target <= 20) stop_ms={s['stop_after_last_chunk_ms']:.0f} "
          f"(target <= {bound:.0f}); baseline one connection: servo_p99_pct={res['one'][0]['p99_pct']:.1f} "
          f"stop_ms={res['one'][1]['stop_after_last_chunk_ms']:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
