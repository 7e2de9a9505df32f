# One closed-loop planning period, replay -> planner (`drivirl.py online --closed-loop`): what the
# re-plan starts from (core.closed_loop.PeriodStart) and the neighbours' log it plans on. The ego
# is the simulated one (nothing of the human's future); the overridden neighbours carry their
# simulated state over (core.environment.WorldStart: state, IDM acceleration, desired speed, held
# lane band); the log window holds the rows of the scene's neighbours over the horizon, in frame
# order. The planner answers with a Trajectory on /planner/reference with the same header.stamp.
# Road frame (REP-103), SI units.
std_msgs/Header header          # stamp = dataset time of the period's first frame
uint32 period                   # re-plan index of the run (0 = its start)
uint32 frame                    # source frame of the period's first step
string location                 # road description name
string config_digest            # core.closed_loop.planner_digest of the loop's settings
int64 ego_id
float64 ego_x                   # m, simulated centre
float64 ego_y                   # m
float64 ego_heading             # rad, from +x towards +y
float64 ego_speed               # m/s along the heading
float64 ego_ax                  # m/s^2
float64 ego_ay                  # m/s^2
float64 ego_length              # m
float64 ego_width               # m
float64 ego_start_speed         # m/s, the ego's speed when the run began
float64 ego_desired_speed       # m/s, the driver's desired speed, fixed when the run began
float64 ego_headway             # s, the driver's preferred time headway, fixed then
# overridden neighbours (element i of every array is vehicle i)
int64[] id
float64[] x                     # m
float64[] y                     # m
float64[] v                     # m/s
float64[] heading               # rad
float64[] accel                 # m/s^2, IDM acceleration at this state
float64[] v0                    # m/s, desired speed at override
float64[] hold_centre           # m, lane band held since the override
float64[] hold_half_width       # m
float64[] band_centre           # m, current lane band
float64[] band_half_width       # m
float64[] length                # m
float64[] width                 # m
# the neighbours' log window (element j of every array is row j)
uint32[] log_frame
int64[] log_id
float64[] log_x                 # m
float64[] log_y                 # m
float64[] log_vx                # m/s
float64[] log_vy                # m/s
float64[] log_ax                # m/s^2
float64[] log_ay                # m/s^2
float64[] log_length            # m
float64[] log_width             # m
int16[] log_lane                # dataset lane id, 0 = unknown
