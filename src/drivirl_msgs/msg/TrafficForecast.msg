# Predicted futures of the vehicles around one ego, struct of arrays, flattened vehicle-major:
# sample k of vehicle i is at index i * steps + k. Road frame (REP-103), SI units.
std_msgs/Header header      # stamp = time of sample 0 (the snapshot the forecast starts from)
int64 ego_id                # ego vehicle the forecast is made for (-1: every vehicle)
string model                # idm_mobil | constant_velocity
float64 dt                  # s between samples
uint32 steps                # samples per vehicle (horizon steps + 1, sample 0 = current state)
int64[] id                  # vehicle ids (len N)
float64[] length            # m (len N)
float64[] width             # m (len N)
float64[] x                 # m (len N * steps)
float64[] y                 # m (len N * steps)
float64[] vx                # m/s (len N * steps)
