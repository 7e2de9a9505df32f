# I-80 (Emeryville, San Francisco Bay Area), NGSIM study area, eastbound, ~1650 ft = 502.92 m.
# Road frame REP-103: x = Local_Y (along travel, m), y = -Local_X (left positive, m).
# Lane 1 is the leftmost lane, a high-occupancy-vehicle (HOV) lane (NGSIM I-80 documentation;
# no driver of the 4:00 pm minute enters it), lanes 2-6 are the mainline, lane 7 is the Powell
# Street on-ramp near the start of the section. kind: hov keeps MOBIL out of lane 1 unless the
# driver is already in it (core.forecasting.mobil_targets).
#
# Lane centres are measured, not nominal: the median Local_X per Lane_ID over all 4,259 rows of
# i80_0400-0415_smoothed_2hz_first60s.csv.gz (I-80 4:00-4:15 pm, first 60 s), times -0.3048:
#   lane:          1       2       3       4       5       6       7
#   median ft:   5.877  17.045  28.855  41.257  53.854  66.277  79.747
#   y_centre m: -1.7912 -5.1952 -8.7951 -12.5752 -16.4147 -20.2013 -24.3069
# Centre spacings are 11.17, 11.81, 12.40, 12.60, 12.42, 13.47 ft, so a nominal 12 ft band would
# leave gaps of up to 1.5 ft between lanes 4-5 and 6-7. Each band's width is the larger of 12 ft
# and the spacing to its neighbours, so the bands overlap slightly and never leave a gap (the
# nearest centre decides the lane).
# Lane 7 is seen in that file at x = 109.7-201.0 m (Local_Y 360-660 ft, front bumpers); its band
# runs from the section start to 201.17 m (660 ft), the last place it is observed.
name: i-80
length_m: 502.92
lanes:
  - {id: 1, y_centre_m: -1.7912,  width_m: 3.6576, x_start_m: 0.0, x_end_m: 502.92, kind: hov}
  - {id: 2, y_centre_m: -5.1952,  width_m: 3.6576, x_start_m: 0.0, x_end_m: 502.92, kind: main}
  - {id: 3, y_centre_m: -8.7951,  width_m: 3.7801, x_start_m: 0.0, x_end_m: 502.92, kind: main}
  - {id: 4, y_centre_m: -12.5752, width_m: 3.8395, x_start_m: 0.0, x_end_m: 502.92, kind: main}
  - {id: 5, y_centre_m: -16.4147, width_m: 3.8395, x_start_m: 0.0, x_end_m: 502.92, kind: main}
  - {id: 6, y_centre_m: -20.2013, width_m: 4.1056, x_start_m: 0.0, x_end_m: 502.92, kind: main}
  - {id: 7, y_centre_m: -24.3069, width_m: 4.1056, x_start_m: 0.0, x_end_m: 201.17, kind: on_ramp}
