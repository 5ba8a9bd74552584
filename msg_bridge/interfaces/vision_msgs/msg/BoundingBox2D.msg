# A 2D bounding box that can be rotated about its center (pixels; the angle in radians).

vision_msgs/Pose2D center
float64 size_x
float64 size_y
