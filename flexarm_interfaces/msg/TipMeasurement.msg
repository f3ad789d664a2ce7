# One sample of the tip sensor.
# header.stamp: plant clock at the instant the tip position was sampled.
# header.frame_id: the fixed (inertial) frame.
std_msgs/Header header

# Running count of measurements published by the plant.
uint64 sequence

# Tip position in the fixed frame (x*, y*, z*), m.
geometry_msgs/Point tip_position
