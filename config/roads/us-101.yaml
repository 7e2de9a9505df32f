# US-101 (Hollywood Freeway, Los Angeles), NGSIM study area, southbound. Road frame REP-103:
# x = Local_Y (along travel, m), y = -Local_X (left positive, m); Local_X = 0 is the left edge
# of lane 1 (median side), so lane k (k = 1..6) has its centre at y = -(k - 0.5) * 3.6576 m.
# Lanes are 12 ft = 3.6576 m wide (0.3048 m/ft exactly).
#
# Length: the paper gives 640 m (2100 ft); the reference code uses 2150 ft = 655.29 m. We pick
# the paper's 640 m. The US-101 tracks we have reach Local_Y ~ 2075 ft = 632.5 m, so both values
# hold every recorded position; only an ego simulated past 640 m would end its rollout earlier
# than in the code (docs/method.md §3.2).
#
# Lane 6 is the auxiliary lane between the on-ramp and the off-ramp (code: x 560-1426 ft).
# Ramps (not drivable: the planner may not target them, but they count as road):
#   on-ramp 7: the code's slanted centreline runs from (480 ft, 5.5 w) to (560 ft, 5 w) in its
#     y-right frame, i.e. our y from -6.0 w = -21.95 m to -5.5 w = -20.12 m at x 146.30-170.68 m.
#     Straight band centred at -5.75 w = -21.0312 m, one lane wide: holds that centreline.
#   off-ramp 8: the code's centreline runs from (1426 ft, 5 w) to (1550 ft, 7 w), i.e. our y
#     from -5.5 w = -20.12 m to -7.5 w = -27.43 m at x 434.62-472.44 m. Straight band centred at
#     -6.5 w = -23.7744 m, two lanes wide (7.3152 m) so that it holds that centreline.
name: us-101
length_m: 640.0
lanes:
  - {id: 1, y_centre_m: -1.8288,  width_m: 3.6576, x_start_m: 0.0,     x_end_m: 640.0,   kind: main}
  - {id: 2, y_centre_m: -5.4864,  width_m: 3.6576, x_start_m: 0.0,     x_end_m: 640.0,   kind: main}
  - {id: 3, y_centre_m: -9.144,   width_m: 3.6576, x_start_m: 0.0,     x_end_m: 640.0,   kind: main}
  - {id: 4, y_centre_m: -12.8016, width_m: 3.6576, x_start_m: 0.0,     x_end_m: 640.0,   kind: main}
  - {id: 5, y_centre_m: -16.4592, width_m: 3.6576, x_start_m: 0.0,     x_end_m: 640.0,   kind: main}
  - {id: 6, y_centre_m: -20.1168, width_m: 3.6576, x_start_m: 170.688, x_end_m: 434.645, kind: auxiliary}
  - {id: 7, y_centre_m: -21.0312, width_m: 3.6576, x_start_m: 146.304, x_end_m: 170.688, kind: on_ramp}
  - {id: 8, y_centre_m: -23.7744, width_m: 7.3152, x_start_m: 434.645, x_end_m: 472.44,  kind: off_ramp}
