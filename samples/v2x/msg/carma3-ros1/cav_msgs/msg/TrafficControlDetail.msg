# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
uint8 choice
uint8 MINSPEED_CHOICE=11
uint8 MAXSPEED_CHOICE=12
uint8 MINHDWY_CHOICE=13
uint8 MAXPLATOONSIZE_CHOICE=20
uint8 MINPLATOONHDWY_CHOICE=21
float64 minspeed
float64 maxspeed
float64 minhdwy
uint8 maxplatoonsize
float64 minplatoonhdwy
