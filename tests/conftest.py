import os

# Offscreen MuJoCo rendering through EGL (Mesa llvmpipe on CPU-only machines).
os.environ.setdefault("MUJOCO_GL", "egl")
