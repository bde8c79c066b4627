# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
uint8[] reqid
uint8 reqseq
uint16 msgtot
uint16 msgnum
uint8[] id
bool params_exists
cav_msgs/TrafficControlParams params
