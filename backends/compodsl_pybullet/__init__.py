"""PyBullet backend for compodsl: scenes via generated URDF / createMultiBody (issue 4)."""
