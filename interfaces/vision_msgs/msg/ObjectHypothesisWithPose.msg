# A class guess together with the object's pose for that class.

# Class and score.
ObjectHypothesis hypothesis

# Pose of a reference point of the object (e.g. box centre or mesh origin), with
# covariance; the frame is given by the enclosing message's header.
geometry_msgs/PoseWithCovariance pose
