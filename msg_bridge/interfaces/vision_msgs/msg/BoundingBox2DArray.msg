# A list of 2D bounding boxes.

std_msgs/Header header
vision_msgs/BoundingBox2D[] boxes
