"""The cube_stacking task folder (task.yaml, scene.py, physics.py, geometry.py)."""
