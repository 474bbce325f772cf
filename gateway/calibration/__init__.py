"""Calibration: cameras from calibration boards (cameras.py, camera_files.py) and the node
map from ranging and vision (nodemap/)."""
