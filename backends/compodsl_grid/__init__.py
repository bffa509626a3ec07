"""Grid (crafting world) backend for compodsl: numpy-vectorised gridworld (issue 6)."""
