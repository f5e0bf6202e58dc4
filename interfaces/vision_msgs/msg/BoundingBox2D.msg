# Image-space box, possibly rotated about its centre; pixel units as floats (sub-pixel).

# Centre position and rotation of the box.
vision_msgs/Pose2D center

# Full width and height of the box, in pixels.
float64 size_x
float64 size_y
