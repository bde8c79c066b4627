# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
std_msgs/Header header
cav_msgs/BSMCoreData core_data
uint8 presence_vector
uint8 HAS_PART_II=1
uint8 HAS_REGIONAL=2
