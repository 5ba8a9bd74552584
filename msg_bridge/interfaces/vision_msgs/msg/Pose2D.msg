# A 2D pose in image space: a position and an orientation angle (radians).

vision_msgs/Point2D position
float64 theta
