# A driving-mode command of the infrastructure (V2I).
# Topic /platoon/v2i_rx: as received by vehicle `receiver`.
# Topic /infrastructure/mode: the infrastructure's authoritative mode (receiver = -1).

# Reception time at the receiver (/platoon/v2i_rx) or the time the infrastructure set
# the mode (/infrastructure/mode).
builtin_interfaces/Time stamp
# Platoon index of the receiving vehicle; -1 for the infrastructure's own record.
int16 receiver
# Mode index (1-based as in the paper: 1 = highway, 2 = urban with the default table).
int8 mode
