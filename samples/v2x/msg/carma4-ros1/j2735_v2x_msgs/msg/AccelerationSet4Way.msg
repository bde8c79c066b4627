# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
int16 longitudinal
int16 lateral
int8 vert
int16 yaw_rate
