# Written for forensic from the field tables of ika-rwth-aachen/etsi_its_messages (etsi_its_cam_msgs)
# listed in docs/ingest.md: names, types and units; field order and omitted containers are ours.
uint8 choice
uint8 CHOICE_BASIC_VEHICLE_CONTAINER_HIGH_FREQUENCY=0
etsi_its_cam_msgs/BasicVehicleContainerHighFrequency basic_vehicle_container_high_frequency
