# A list of 3D bounding boxes.

std_msgs/Header header
vision_msgs/BoundingBox3D[] boxes
