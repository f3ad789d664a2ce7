# Full state of the simulated plant.

# Plant status.
uint8 STATUS_RUNNING=0
uint8 STATUS_DIVERGED=1
uint8 STATUS_HOLD=2
# Waiting at t = 0 for an observer to say it is ready (ObserverReady).
uint8 STATUS_WAITING=3
# Stopped by a safety rule (watchdog, implausible input): braked, waiting to be re-armed.
uint8 STATUS_FAULT=4

# header.stamp: plant clock at this state.
std_msgs/Header header

# Running count of states published by the plant.
uint64 sequence

# Session token: drawn at the plant's start and at each reset; an observer answers it.
uint64 session

# Plant time (s since the start of the session).
float64 time

# Joint angles, rad, and joint rates, rad/s.
float64 theta
float64 theta_dot
float64 phi
float64 phi_dot

# Slide, m.
float64 slide

# Transverse nodal displacements (m) and velocities (m/s) of the beam, nodes 1..n.
float64[] u_y
float64[] u_y_dot
float64[] u_z
float64[] u_z_dot

# Tip slope angles, rad.
float64 theta_tip
float64 phi_tip

# Joint torques, N m.
float64 torque_theta
float64 torque_phi

# Tip position in the fixed frame (x*, y*, z*), m.
geometry_msgs/Point tip_position

# Sequence number of the last applied JointCommand.
uint64 command_sequence

# header.stamp of that JointCommand.
builtin_interfaces/Time command_stamp

# Plant clock when that JointCommand arrived.
builtin_interfaces/Time command_received

# One of the STATUS_* constants.
uint8 status

# Why the plant is not running (waiting, hold, diverged, fault); empty while running.
string reason
