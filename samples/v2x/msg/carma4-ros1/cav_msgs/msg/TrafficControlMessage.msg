# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
uint8 choice
uint8 TCMV01=1
cav_msgs/TrafficControlMessageV01 tcm_v01
