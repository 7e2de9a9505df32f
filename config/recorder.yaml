# Parameters of the recorder node (drivirl_nodes.nodes.recorder).
/**:
  ros__parameters:
    bag_name: ""             # "" = drivirl_<date>_<time>
    bags_dir: ""             # "" = <project>/bags
    topics: ["/clock", "/traffic", "/road", "/forecast", "/planner/candidates", "/planner/plan", "/markers", "/reward_weights", "/diagnostics", "/online_curve"]
    all_topics: false
    queue_depth: 1000        # best-effort topics only; reliable topics are KEEP_ALL (no eviction)
    drain_s: 1.0             # after Ctrl-C/SIGTERM: keep taking delivered messages until idle this long
    metadata: [""]           # "key=value" custom data written into the bag metadata
