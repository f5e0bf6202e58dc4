# One 3D detection: class scores plus an oriented 3D box.

std_msgs/Header header

# Class scores, each with a pose; unlisted classes count as score 0.
ObjectHypothesisWithPose[] results

# Box around the object.
BoundingBox3D bbox

# Optional tracking id, stable across messages for the same object.
string id

# The input data is not included: match it by header stamp.
