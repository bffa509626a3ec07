"""MuJoCo backend for compodsl: scenes built with mujoco.MjSpec (issue 4)."""
