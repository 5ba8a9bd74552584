# A point in 2D image space (pixel coordinates).

float64 x
float64 y
