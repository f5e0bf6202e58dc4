# Class scores for a whole input (no location), e.g. from an image classifier.

std_msgs/Header header

# Scores of some classes (not necessarily all of them).
ObjectHypothesis[] results

# The input data is not included: match it by header stamp.
