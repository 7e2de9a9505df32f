# Learned linear reward weights of one driver (or the general model). Published latched.
std_msgs/Header header
string driver_id            # "general" or a vehicle id
string[] feature_names      # len K
float64[] weights           # len K, reward = weights . (features / feature_scales)
float64[] feature_scales    # len K
uint32 training_scenes
float64 training_log_likelihood   # mean log-probability of the demonstrations
string summary_yaml         # training summary (mode, seed, data, epochs) as YAML text
