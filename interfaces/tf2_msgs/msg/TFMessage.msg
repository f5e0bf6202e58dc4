# A batch of transforms (the /tf and /tf_static topics).
geometry_msgs/TransformStamped[] transforms
