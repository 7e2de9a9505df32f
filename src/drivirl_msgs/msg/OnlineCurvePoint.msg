# One point of the online curve of an ego learned while it drives (trainer, online mode; on
# /online_curve, latched): when window k of the ego completes, its human likeness with the
# weights learned from windows 1..k-1 (version k-1) and with the general model. Stamp: the
# /traffic snapshot that completed window k.
std_msgs/Header header
string driver_id              # the ego's vehicle id
uint32 windows_seen           # k - 1: the windows behind the personalized weights scored
float64 seconds_observed      # windows_seen x the window length [s]
uint32 weights_version        # the version scored (= windows_seen)
float64 hl_online_m           # HL of window k [m] (top-k min FDE), personalized online
float64 hl_general_m          # HL of window k [m], the general model
bool valid_demo               # window k's demonstration passed the validity filter
