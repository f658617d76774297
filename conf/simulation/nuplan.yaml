# Closed-loop simulation and metrics on nuPlan (the devkit's closed-loop conventions).
history_s: 2.0            # 2 s of logged history the policy observes before it drives
horizon_s: 15.0           # 15 s scenarios at 10 Hz
replan_every: 1
footprint:                # the Pacifica: poses are the rear axle, the box centre is 1.461 m ahead
  length: 5.176
  width: 2.297
  centre_offset: 1.461
offroad: drivable         # drivable_area_compliance: a footprint corner > 0.3 m outside the drivable area
metrics:
  lateral_m: 2.0
  l5kit_m: 4.0
  drivable_m: 0.3
  discomfort_mps2: 3.0
