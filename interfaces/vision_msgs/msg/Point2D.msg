# A point in pixel coordinates (x right, y down, as in sensor_msgs/Image).

float64 x
float64 y
