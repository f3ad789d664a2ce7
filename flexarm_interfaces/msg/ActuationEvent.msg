# One joint command as the plant handled it, on topic actuation (reliable, one message per
# command the plant received): the application instants that an offline twin of a DDS run
# replays, and the commands the plant refused.

# Outcomes.
uint8 OUTCOME_APPLIED=0
# Applied on arrival: its due time had already passed.
uint8 OUTCOME_LATE=1
# Not applied (reason says why: foreign sender, implausible stamp or value, superseded).
uint8 OUTCOME_DROPPED=2
# Applied with its accelerations clamped to the joint limit.
uint8 OUTCOME_CLAMPED=3

# header.stamp: plant clock (the base of TipMeasurement stamps) when the command took effect,
# or when it was dropped.
std_msgs/Header header

# The plant session (PlantState.session).
uint64 session

# JointCommand.sequence, measurement_sequence and measurement_stamp of the command.
uint64 command_sequence
uint64 measurement_sequence
builtin_interfaces/Time measurement_stamp

# Plant clock when the command arrived.
builtin_interfaces/Time received

# Joint accelerations as applied, rad/s^2 (after clamping; the held ones when dropped).
float64 theta_acceleration
float64 phi_acceleration

# One of the OUTCOME_* constants, and the reason for a drop or a clamp (empty otherwise).
uint8 outcome
string reason
