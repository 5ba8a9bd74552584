# Class probabilities for an input (an image, a point cloud, a region of either), without poses.

std_msgs/Header header
ObjectHypothesis[] results
