# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
uint16 vehicle_width
uint16 vehicle_length
