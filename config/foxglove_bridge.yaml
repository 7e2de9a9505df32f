# Parameters of the Foxglove bridge node (drivirl_nodes.ros.nodes.foxglove_bridge).
/**:
  ros__parameters:
    host: "127.0.0.1"        # bind address; only widen it on purpose (--foxglove-host)
    port: 8765               # ws://localhost:8765 (0 = any free port, printed at start)
    topics: ["/clock", "/traffic", "/road", "/forecast", "/planner/candidates", "/planner/plan", "/markers", "/reward_weights", "/diagnostics", "/online_curve"]
    all_topics: false
    queue_depth: 100         # best-effort keep-last subscriptions: never back-pressure publishers
    message_backlog: 256     # per client; the oldest message is dropped for a slow client
    discovery_period_s: 0.2
    rematch_after_s: 3.0     # a subscription matching none of the graph's publishers this long is made again
