# Internal state of the observer/controller.

# header.stamp: observer clock at this estimate.
std_msgs/Header header

# Running count of observer states published.
uint64 sequence

# State estimate of the theta channel (alpha_hat_1), one channel's state vector of the
# observer model (length 2*n_hat+2; entries in m, m/s, rad, rad/s as in the model's layout).
float64[] estimate_theta

# State estimate of the phi channel (alpha_hat_2), same layout as estimate_theta.
float64[] estimate_phi

# Control mode, one of the JointCommand MODE_* constants.
uint8 mode

# Tip error delta (x, y, z), m.
float64[3] delta

# Sample period in force (dt), s.
float64 sample_period

# Running count of missed samples (as in JointCommand.missed_samples).
uint64 missed_samples

# Running count of late samples (measurements that arrived late).
uint64 late_samples
