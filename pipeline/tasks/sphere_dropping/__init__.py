"""The sphere_dropping task folder (task.yaml, scene.py, physics.py, geometry.py)."""
