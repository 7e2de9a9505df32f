# MOBIL lane-change settings (core.idm.load_mobil). Model: Kesting, Treiber & Helbing (2007),
# "General lane-changing model MOBIL for car-following models", Transp. Res. Rec. 1999: change
# when  (a_new - a_old) + p (followers' change) + side bias  >=  a_th + keep-lane bias
# (+ keep-right bias to the left, - to the right: their asymmetric variant), and the new
# follower brakes less than b_safe.
#
# paper: the paper's IDM+MOBIL baseline (Sec. V): p 0.01, a_th 0.2, b_safe 2; every lane kind
#   ordinary (ramps are never entered), incentive at v0 = v(t0).
# calibrated: the paper's p and b_safe; lane rules on (HOV only for drivers already in it,
#   auxiliary lanes cost 0.5 m/s^2, leaving an on-ramp earns 1.0 m/s^2: judgement, not fitted);
#   incentive at the desired speed max(v(t0), 65 mph = 29.06 m/s, the posted limit on both
#   NGSIM freeways); keep_lane_bias and keep_right_bias fitted so that the baseline's rate of
#   5 s windows with a lane change matches the humans' on the clean protocol's TRAINING windows
#   of I-80 and CommonRoad (never test): `python3 ros2_ws/drivirl.py protocol --calibrate-mobil`
#   prints the grid; the numbers below are its choice. Run of 2026-12-15 (after the centre fix):
#   242 training windows (I-80 216, CommonRoad 26), humans change lane in 4.1 %; bias 0 -> 12.4 %,
#   0.6 -> 7.0 %, 1.0 -> 5.8 %, 1.5 -> 4.1 % (chosen), 2.0 -> 3.3 %; keep-right 0.3 moved the
#   rate by < 0.5 points (not needed: US freeways allow passing on both sides).
# Note: with IDM the free-road term 1 - (v/v0)^4 appears in a_old and a_new alike, so the
#   desired speed cancels in the incentive except where IDM's output clip binds.
paper:
  politeness: 0.01
  a_threshold: 0.2
  b_safe: 2.0
  keep_lane_bias: 0.0
  keep_right_bias: 0.0
  desired_speed_mps: null
  lane_rules: false
  auxiliary_bias: 0.0
  ramp_exit_bonus: 0.0
calibrated:
  politeness: 0.01
  a_threshold: 0.2
  b_safe: 2.0
  keep_lane_bias: 1.5
  keep_right_bias: 0.0
  desired_speed_mps: 29.06
  lane_rules: true
  auxiliary_bias: 0.5
  ramp_exit_bonus: 1.0
