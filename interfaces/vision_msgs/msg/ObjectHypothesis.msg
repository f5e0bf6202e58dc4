# A class guess without pose.

# Class identifier; look its meaning up in the pipeline's metadata (see VisionInfo).
string class_id

# Confidence, conventionally in [0, 1].
float64 score
