"""``perception ros-bridge``: the detections (and optionally the frames) as ROS 2 messages."""
