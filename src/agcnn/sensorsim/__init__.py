"""Synthetic vehicle logs from real crowds: a VLP-16 lidar and three fisheye cameras with a detector model,
ray-cast against pedestrians, ground, poles, walls and poster boards (issue 11, item 4)."""
