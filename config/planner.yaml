# Parameters of the planner node (drivirl_nodes.nodes.planner).
/**:
  ros__parameters:
    use_sim_time: true
    ego_ids: [0]                 # ego vehicle id(s) to plan for (pass-unique ids of /traffic)
    period_s: 1.0                # planning period [s of sim time]; cycles at frames that are multiples
    environment_mode: forecast   # forecast (neighbours from /forecast) | log_replay (logged futures, offline scene)
    weights_dir: ""              # "" = config/weights: <ego>.yaml, else general.yaml, else an error; closed loop: from its driving/ (train's driving weights) when present
    temperature: 1.0             # Boltzmann temperature of the candidate probabilities
    sampling: clean              # clean (11 speeds, available lanes, no noise) | paper_code (10 speeds, 3 laterals, noise)
    speed_offsets_mps: [0.0]     # target speed offsets [m/s]; one value = default (-5..5 step 1)
    lateral_noise_std_m: -1.0    # < 0 = default of the sampling space
    environment: clean           # environment model: clean | paper
    neighbour_range_m: 50.0      # log_replay: neighbours within this distance (core.scenes.scene_at)
    horizon_s: 5.0
    hl_top_k: 3                  # human likeness = min FDE over the top-k candidates
    deadline_s: 0.0              # 0 = one planning period after the cycle became ready
    skip_late_cycles: false      # true: when behind, plan only the newest ready cycle per ego
    status_period_s: 1.0         # wall-clock period of the status on /diagnostics
    markers_hz: 2.0              # wall-clock cap of the planner markers on /markers (0 = none)
    section_x_max_m: 0.0         # end of the road section [m]; an ego beyond it has left (0 = road length)
    location: ""                 # road description if no /road is published ("" = from /road)
