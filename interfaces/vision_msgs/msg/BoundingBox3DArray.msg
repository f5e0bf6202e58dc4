# A stamped list of 3D boxes.
std_msgs/Header header
vision_msgs/BoundingBox3D[] boxes
