# Image-plane pose: position plus rotation in radians (counter-clockwise positive).

vision_msgs/Point2D position
float64 theta
