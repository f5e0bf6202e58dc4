# All 2D detections of one input.

std_msgs/Header header

# The detections (possibly several candidates per object).
Detection2D[] detections
