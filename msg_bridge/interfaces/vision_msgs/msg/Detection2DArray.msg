# A list of 2D detections.

std_msgs/Header header
Detection2D[] detections
