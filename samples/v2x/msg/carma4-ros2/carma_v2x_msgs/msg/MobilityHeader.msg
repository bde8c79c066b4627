# Written for forensic from the field tables of the CARMA sources listed in docs/ingest.md
# (names, types and units; field order and omitted sub-messages are ours).
string sender_id
string recipient_id
string sender_bsm_id
string plan_id
uint64 timestamp
