"""3D module: from a depth frame and a 2D quadrilateral to an object's size, pose and distance."""
