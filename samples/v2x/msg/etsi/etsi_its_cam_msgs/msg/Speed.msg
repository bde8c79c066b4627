# Written for forensic from the field tables of ika-rwth-aachen/etsi_its_messages (etsi_its_cam_msgs)
# listed in docs/ingest.md: names, types and units; field order and omitted containers are ours.
etsi_its_cam_msgs/SpeedValue speed_value
etsi_its_cam_msgs/SpeedConfidence speed_confidence
