# One class id -> class name pair.

# Numeric class id; the maximum of the id type (65535 here) means "UNLABELED".
uint16 class_id

# Human-readable class name.
string class_name
