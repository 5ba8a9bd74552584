# The class map of a detector or segmenter (id -> name) and its score threshold.

std_msgs/Header header
vision_msgs/VisionClass[] class_map
float32 threshold
