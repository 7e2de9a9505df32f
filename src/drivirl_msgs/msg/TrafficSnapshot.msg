# One frame of traffic, struct of arrays (element i of every array is vehicle i).
# Road frame (REP-103): x along the direction of travel, y to the left, frame_id "road". SI units.
std_msgs/Header header      # stamp = dataset time of the frame (NGSIM Global_Time)
uint32 frame                # frame index on the 0.1 s grid of the source
string location             # road description name: us-101, i-80, commonroad:<scenario>, ...
bool synthetic              # true for drivirl's generated default traffic (not NGSIM)
int64[] id                  # vehicle id (pass-unique)
float64[] x                 # m, longitudinal position of the vehicle centre
float64[] y                 # m, lateral position of the vehicle centre (left positive)
float64[] vx                # m/s
float64[] vy                # m/s
float64[] ax                # m/s^2
float64[] ay                # m/s^2
float64[] length            # m
float64[] width             # m
int16[] lane                # dataset lane id (NGSIM Lane_ID), 0 = unknown
