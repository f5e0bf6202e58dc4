# All 3D detections of one input.

std_msgs/Header header

# The detections (possibly several candidates per object).
Detection3D[] detections
