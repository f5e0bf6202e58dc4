# Static description of a vision pipeline, published on its own topic (like CameraInfo).

# Stamp and frame.
std_msgs/Header header

# Pipeline name, meaningful to users.
string method

# Where the class metadata database lives (e.g. a parameter holding XML).
string database_location

# Database version; bumped whenever the pipeline switches to new metadata.
int32 database_version
