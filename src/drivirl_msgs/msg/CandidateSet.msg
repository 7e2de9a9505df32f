# The candidates of one planning cycle with their features, rewards and probabilities.
# M candidates, K features, each path `steps` samples; matrices are row-major flattened.
std_msgs/Header header      # stamp = time of the ego state the cycle planned from
int64 ego_id
string weights_driver_id    # driver id of the weights used (a vehicle id or "general")
float64 temperature         # Boltzmann temperature of the probabilities
float64 dt                  # s between path samples
uint32 steps                # samples per path
string[] feature_names      # len K
float64[] feature_scales    # len K, the normalization the weights were learned with
float64[] weights           # len K
float64[] features          # M x K raw (unnormalized) accumulated features
float64[] rewards           # len M
float64[] probabilities     # len M, sums to 1
float64[] target_vx         # m/s, len M
float64[] target_y          # m, len M
int8[] lateral              # len M: -1 right, 0 keep, +1 left
float64[] x                 # m, M x steps executed (rolled-out) ego path
float64[] y                 # m, M x steps
uint32 chosen               # index of the most probable candidate
