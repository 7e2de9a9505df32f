# Parameters of the trainer node (drivirl_nodes.nodes.trainer).
/**:
  ros__parameters:
    bags: [""]               # bag directories (rosbag2, MCAP) to learn from
    data: [""]               # and/or source files/dirs read directly (NGSIM, CommonRoad)
    location: ""             # road description override (us-101, i-80); "" = the bag's /road
    drivers: [""]            # vehicle ids or '<location>:<id>'; [""] = all with min_scenes
    min_scenes: 0            # 0 = the mode's default (paper 10, clean 5)
    mode: "clean"            # clean | paper
    variants: ["proposed", "no_interaction", "no_reactive", "forecast"]
    seed: 0                  # split, candidate noise, IRL init
    n_train: 0               # training scenes per driver; 0 = default (35)
    epochs: 0                # IRL epochs; 0 = default (200)
    out_dir: ""              # "" = runs/trainer_<date>/weights (never config/weights silently)
    force: false             # replace weights files already in out_dir
    scheduler: "local"       # local (Dask LocalCluster on all cores) | serial | tcp://host:8786
    n_workers: 0             # 0 = all available cores
    cache_dir: ""            # feature buffer cache; "" = none
    linger_s: -1.0           # keep the latched weights up this long after training; < 0 = until Ctrl-C
    progress: true           # tqdm bar over drivers
    driving: true            # also the driving weights in out_dir/driving/ (closed-loop planner)
    allow_gaps: false        # true: train on a bag that lost /traffic frames (counted, logged)
    online_ego: 0            # > 0: online mode, learn this ego from /traffic as its windows complete
    population: ""           # online mode: population file (protocol --types --out DIR writes one)
