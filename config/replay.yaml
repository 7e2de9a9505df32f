# Parameters of the replay node (drivirl_nodes.nodes.replay).
/**:
  ros__parameters:
    source: ""               # NGSIM file (18/25 columns, .txt/.csv[.gz]), CommonRoad .xml, data dir; "" = synthetic default
    location: ""             # road description (us-101, i-80); "" = from the file name
    start_offset_s: 0.0      # s from the first frame
    duration_s: 0.0          # s; 0 = to the end
    vehicle_ids: [0]         # [0] = all vehicles
    rate: 1.0                # 1.0 real time, 10.0 ten times faster, 0 = as fast as subscribers acknowledge
    loop: false
    passes: 0                # with loop: stop after this many passes (0 = endless)
    wait_for_subscribers: 0  # wait for this many /traffic subscribers before starting
    wait_timeout_s: 30.0
    markers_hz: 10.0         # wall-clock cap of /markers (Foxglove draws this comfortably)
    marker_ego_ids: [0]      # vehicles drawn as egos (orange); [0] = none
    synthetic_seed: 0
    progress_period_s: 5.0
    queue_depth: 1000        # /traffic and /clock publisher history
    ack_window: 100          # frames the replay may run ahead of what the recorder has written
    stall_timeout_s: 10.0    # no frame written for this long: stop (exit 3), never publish into the void
