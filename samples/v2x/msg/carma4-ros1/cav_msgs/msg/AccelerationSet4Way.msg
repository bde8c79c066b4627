# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
uint8 presence_vector
uint8 ACCELERATION=1
uint8 ACCELERATION_VERTICAL=2
uint8 YAWRATE=4
float32 longitudinal
float32 lateral
float32 vert
float32 yaw_rate
