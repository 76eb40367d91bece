"""The cube_tower task folder (task.yaml, scene.py, physics.py, geometry.py): three cubes stacked in turn."""
