"""``focuspool-xarm``: a policy server's chunks on a UFactory xArm7, real or simulated.

    policy -> ChunkExecutor (10 Hz) -> XArmRobot -> SafetyLayer -> ServoStreamer (servo rate) -> backend

- ``backend``: the narrow interface every arm implements (:class:`ArmBackend`) and
  the camera interface (:class:`Camera`);
- ``sdk``: the real arm through xarm-python-sdk (servo mode 1);
- ``sim``: robosuite's XArm7 in the Lift scene, the same interface in simulation;
- ``cameras``: RealSense and OpenCV capture devices, centre-cropped and resized;
- ``safety``: workspace box, step, speed and acceleration limits, gripper range;
- ``streamer``: the servo-rate thread (interpolation, rate limits, deadlines, dry run);
- ``robot``: the executor's robot (observe / apply) over a backend and its cameras;
- ``record``: demonstrations in the project's HDF5 layout;
- ``cli``: ``focuspool-xarm run`` and ``focuspool-xarm record``.

docs/xarm.md has the whole story: network, firmware, modes, every safety parameter,
the stop procedure and what was tested only in simulation.
"""
