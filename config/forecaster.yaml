# Parameters of the forecaster node (drivirl_nodes.nodes.forecaster).
/**:
  ros__parameters:
    use_sim_time: true
    ego_ids: [0]             # egos to forecast around; [0] = none
    model: idm_mobil         # idm_mobil (paper baseline IDM a 1.3 b 0.7 tau 1.2 s0 1.5 + MOBIL) | constant_velocity
    period_s: 1.0            # planning period (sim time): forecasts at frames that are multiples of it
    horizon_s: 5.0           # forecast horizon; dt is the 0.1 s grid
    neighbour_range_m: 50.0  # forecast the vehicles within this longitudinal distance of the ego
    v0_mps: 0.0              # IDM desired speed; 0 = each vehicle's current speed
    mobil: paper             # config/mobil.yaml setting: paper | calibrated (lane rules, bias)
    location: ""             # road description if no /road is published ("" = from /road)
