# A stamped list of 2D boxes.
std_msgs/Header header
vision_msgs/BoundingBox2D[] boxes
