# General weights of the 'extended' variant, fitted by the real protocol on every training window
# of the shared data (54 evaluated drivers, 322 training scenes after the validity filter):
#   protocol --data $DRIVIRL_DATA --mode clean --variants extended --workers 2 --out OUT
#   (OUT/weights/extended/general.yaml, branch h-traits at a0a02ee). Regenerate when the feature set changes.
driver_id: general
feature_names:
- speed
- abs_ax
- abs_ay
- abs_jerk_x
- front_risk
- rear_risk
- collision
- interaction
- speed_shortfall
- speed_shortfall_end
- flow_speed_deviation
- headway_shortfall
weights:
- 1.1435577915800301
- -4.305546067009959
- -13.64714900805533
- 15.490015773698916
- -0.9111480506948417
- -2.437217442500035
- -10.0
- -8.971502214271434
- -4.377829758227658
- -1.608371349323705
- -8.662821853862978
- -4.694505959202033
feature_scales:
- 1207.6651867220767
- 114.41773911136436
- 120.22570755456846
- 287.8049794792403
- 31.000521349222335
- 28.72715082821656
- 1.0
- 698.0423055990059
- 448.89031886743254
- 11.519385956954203
- 360.84380545977893
- 70.94081041000968
summary:
  scenes: 322
  epochs: 200
  objective: -679.3566603288457
  log_likelihood: -2.0895509976625513
  feature_difference: 0.0015945648409598481
  human_likeness: 1.5682708878326765
  iterations: 24
  converged: true
  gradient_norm: 5.058170486002544e-07
  message: 'CONVERGENCE: RELATIVE REDUCTION OF F <= FACTR*EPSMCH'
  optimizer: lbfgs
  include_human_in_partition: true
  gradient: sum
  l2: 0.01
  lr: 0.05
  seed: 0
  fixed:
    collision: -10.0
  prior_strength: 0.0
