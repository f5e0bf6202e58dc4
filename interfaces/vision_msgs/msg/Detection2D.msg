# One detection in an image: class scores plus a 2D box.

std_msgs/Header header

# Class scores, each with a pose.
ObjectHypothesisWithPose[] results

# Box around the object in the image.
BoundingBox2D bbox

# Optional tracking id, stable across messages for the same object.
string id

# The input data is not included: match it by header stamp.
