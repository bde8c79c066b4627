# Written for forensic from the field tables of ika-rwth-aachen/etsi_its_messages (etsi_its_cam_msgs)
# listed in docs/ingest.md: names, types and units; field order and omitted containers are ours.
etsi_its_cam_msgs/Heading heading
etsi_its_cam_msgs/Speed speed
etsi_its_cam_msgs/VehicleLength vehicle_length
etsi_its_cam_msgs/LongitudinalAcceleration longitudinal_acceleration
