# A closed-loop driver's answer to one /closed_loop/world_start (header: the world start's stamp):
# the reference trajectory the replay executes for the period, and which of the driver's
# candidates it is (chosen -1 and probability NaN for a driver without candidates).
std_msgs/Header header
drivirl_msgs/Trajectory trajectory
int32 chosen
float64 probability
