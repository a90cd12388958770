# One telemetry sample of a hilare robot, as the robot sent it.
# stamp is the robot's clock mapped onto the host's (the MCAP log time is the receive time).
builtin_interfaces/Time stamp
# The robot's own clock, ms since it booted.
uint32 robot_time_ms
# Odometry pose in the arena.
float32 x_mm
float32 y_mm
float32 theta_rad
# Wheel steps since boot, forward positive.
int32 steps_left
int32 steps_right
# Velocities the wheels executed over the last control cycle.
float32 v_mm_s
float32 omega_rad_s
# Index of the waypoint being tracked.
uint16 waypoint_index
# no_plan, ready, running, paused, completed, stopped or faulted.
string state
# Reference velocity of the controller parameters in force.
float32 v_r_mm_s
# The plan the robot runs (as in /ROBOT/plan_mm), when has_plan_id.
bool has_plan_id
uint32 plan_id
