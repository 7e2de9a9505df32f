# The road the traffic drives on: straight lane bands in the road frame (REP-103), struct of
# arrays (element i of every array is lane band i). Published latched on /road by the replay,
# so a bag alone is enough to rebuild scenes (CommonRoad roads come from lanelets, not config).
std_msgs/Header header
string name                 # road description name (us-101, i-80, commonroad:<scenario>)
float64 length              # m
int32[] lane_id             # dataset lane id (a lane may consist of several bands)
float64[] y_centre          # m, lateral centre of the band (left positive)
float64[] width             # m
float64[] x_start           # m
float64[] x_end             # m
string[] kind               # main | auxiliary | on_ramp | off_ramp
