# Static description of a pipeline's labels: maps numeric class ids to names.
# Publish it on its own topic (latched/transient local), like CameraInfo.

# Stamp and frame.
std_msgs/Header header

# id -> name pairs; the largest id of the id type (65535 for uint16) means "UNLABELED".
vision_msgs/VisionClass[] class_map

# Confidence threshold (0..1) the pipeline applies.
float32 threshold
