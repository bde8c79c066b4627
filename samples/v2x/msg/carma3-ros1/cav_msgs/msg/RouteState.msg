# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
std_msgs/Header header
float64 down_track
float64 cross_track
float64 lanelet_downtrack
int64 lanelet_id
float64 speed_limit
uint8 state
