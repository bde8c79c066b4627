# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
uint8 msg_count
uint8[] id
uint16 sec_mark
int32 latitude
int32 longitude
int32 elev
uint16 speed
uint16 heading
int8 angle
j2735_v2x_msgs/AccelerationSet4Way accel_set
j2735_v2x_msgs/VehicleSize size
