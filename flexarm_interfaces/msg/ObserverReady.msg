# The observer's half of the start handshake, on topic observer_ready (reliable, transient
# local, depth 1). The plant starts (realtime: integrating; lockstep: publishing measurements)
# only once an observer has said it is ready for the plant's current session, and it accepts
# joint commands only from that observer.

# header.stamp: observer clock when it became ready.
std_msgs/Header header

# The plant session this observer synchronised to (PlantState.session); 0 = none.
uint64 session

# Sequence of the PlantState the observer initialised from.
uint64 plant_state_sequence

# Plant time of that state (s since the plant's start): the estimator starts there.
float64 plant_time

# Sample period the observer starts with (s).
float64 sample_period

# Loop variant of the observer (flexarm_observer loop registry name).
string loop_variant

# True: ready to command this session. False: withdrawn (shutting down, resetting).
bool ready
