"""Simulation: the robosuite environment factory (``env``), the project's extra
tasks (``tasks``) and the scripted experts (``experts``)."""
