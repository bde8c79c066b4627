# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
uint8 presence_vector
uint8 VEHICLE_WIDTH=1
uint8 VEHICLE_LENGTH=2
float32 vehicle_width
float32 vehicle_length
