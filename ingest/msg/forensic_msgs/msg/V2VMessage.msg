# A V2V message as received by a follower from its predecessor.
# Topic /platoon/v2v_rx. One message per reception; nothing is written when nothing arrives.

# Reception time at the receiver (assigns the message to the receiver's sample).
builtin_interfaces/Time stamp
# Platoon index of the sender (the receiver's predecessor in a CACC platoon).
int16 sender
# Platoon index of the receiver.
int16 receiver
# Sender's message counter as received (a replayed message carries its old number).
int64 seq
# The sender's control u_{i-1} (desired acceleration) carried by the message, m/s^2.
float64 u_mps2
