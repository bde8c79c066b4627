# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
std_msgs/Header header
j2735_v2x_msgs/BSMCoreData core_data
