"""The robosuite simulator on the robot side (the ``sim`` extra: robosuite, mujoco,
h5py, imageio): the environment factory and camera geometry (``env``), the
project's extra tasks such as StackThree (``tasks``), a simulated robot for the
chunk executor and closed-loop episodes against any policy (``episodes``),
attention-overlay videos (``video``) and the ``focuspool-sim`` command (``cli``).

Training imports it for collection and evaluation; the scripted experts stay in
``training.sim``."""
