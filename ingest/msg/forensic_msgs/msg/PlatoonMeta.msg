# Description of the recorded platoon, written once at the start (latched).
# Topic /platoon/meta.

# Time the description was written.
builtin_interfaces/Time stamp
# Vehicle ids by platoon index (vehicle_ids[0] is the leader).
string[] vehicle_ids
# Mode table: index, name, controller gains [kp, kd, kdd] (3 per mode, flattened, in the
# order of mode_index) and time headway in s. Empty arrays: model not known.
int8[] mode_index
string[] mode_name
float64[] mode_gains
float64[] mode_time_headway_s
# Engine time constant Sigma in s, standstill distance in m, vehicle length in m;
# NaN when not known.
float64 engine_time_constant_s
float64 standstill_m
float64 vehicle_length_m
# What a follower's controller does when V2V messages stop: "hold" (the last value).
string v2v_loss_policy
# Free text (recorder name and version).
string description
