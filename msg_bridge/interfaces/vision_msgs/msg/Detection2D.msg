# A 2D detection: class hypotheses with poses and a 2D bounding box.

std_msgs/Header header
ObjectHypothesisWithPose[] results
BoundingBox2D bbox
string id
