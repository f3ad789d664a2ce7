# Joint command sent by the observer/controller to the plant.

# Control modes.
uint8 MODE_COARSE=0
uint8 MODE_FINE=1
uint8 MODE_HOLD=2

# header.stamp: observer clock when the command was computed.
std_msgs/Header header

# Running count of commands published by the observer.
uint64 sequence

# The plant session the observer is synchronised to (ObserverReady.session).
uint64 session

# Sequence number of the TipMeasurement this command answers.
uint64 measurement_sequence

# header.stamp of that TipMeasurement.
builtin_interfaces/Time measurement_stamp

# Joint angular accelerations, rad/s^2.
float64 theta_acceleration
float64 phi_acceleration

# Slide (clamp distance from the joint centre), m.
float64 slide

# One of the MODE_* constants.
uint8 mode

# Sample period in force (the controller's dt), s.
float64 sample_period

# Observer's running count of missed samples.
uint64 missed_samples
