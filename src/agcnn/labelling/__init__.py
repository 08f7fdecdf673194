"""Automatic labelling (the paper's Section IV-A): a vehicle's ROS 2 bag → world-frame pedestrian tracks."""
