# Oriented 3D box (6 DOF), metres.

# Pose of the box centre.
geometry_msgs/Pose center

# Full extent of the box along its own x, y and z axes, metres.
geometry_msgs/Vector3 size
