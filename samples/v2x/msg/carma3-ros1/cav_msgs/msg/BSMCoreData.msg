# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
uint16 presence_vector
uint16 SEC_MARK=1
uint16 LATITUDE=2
uint16 LONGITUDE=4
uint16 ELEVATION=8
uint16 SPEED=16
uint16 HEADING=32
uint16 STEER_WHEEL_ANGLE=64
uint8 msg_count
uint8[] id
uint16 sec_mark
float64 latitude
float64 longitude
float32 elev
float32 speed
float32 heading
float32 angle
cav_msgs/AccelerationSet4Way accelSet
cav_msgs/VehicleSize size
