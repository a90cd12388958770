# A plan committed to a hilare robot, exactly as uploaded (mm), with the id telemetry names.
builtin_interfaces/Time stamp
uint32 plan_id
# Waypoint i is (x_mm[i], y_mm[i]).
float32[] x_mm
float32[] y_mm
