# One class of a detector: its numeric id and human-readable name.

uint16 class_id
string class_name
