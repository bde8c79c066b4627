# One vehicle's own state from its GNSS/odometry, one message per vehicle per sample.
# Topic /platoon/state. Maps to one trace row (t_ns = stamp, vehicle = index).

# Measurement time of the sample (the trace's t_ns); not the log time.
builtin_interfaces/Time stamp
# The vehicle's id in the recording, e.g. "cav-03".
string vehicle_id
# Position in the platoon: 0 = leader, 1..n followers in order.
int16 index
# Position of the front bumper along the road, m.
float64 pos_m
# Speed, m/s.
float64 speed_mps
# Acceleration, m/s^2.
float64 accel_mps2
# Gap to the predecessor, rear bumper of the predecessor to own front bumper, m.
# NaN for the leader (no predecessor).
float64 gap_m
