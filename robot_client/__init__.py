"""Simulated ALOHA robot client for the GE-Act server: scenes, tasks, experts, control loop, stress tests.

Imports only geact_proto from this project (docs/design.md section 5.5).
"""

import os

# Headless rendering with Mesa llvmpipe (docs/design.md section 3); must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
