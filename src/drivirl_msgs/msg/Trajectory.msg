# A timed trajectory of one vehicle; sample k is at header.stamp + k * dt. Road frame, SI units.
std_msgs/Header header
int64 vehicle_id
float64 dt                  # s
float64[] x                 # m
float64[] y                 # m
float64[] vx                # m/s
float64[] vy                # m/s
float64[] ax                # m/s^2
float64[] ay                # m/s^2
