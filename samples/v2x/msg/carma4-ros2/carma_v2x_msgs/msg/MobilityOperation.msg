# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
carma_v2x_msgs/MobilityHeader m_header
string strategy
string strategy_params
