# Closed-loop simulation and metrics on Lyft (l5kit's closed loop; the paper's Table 1 definitions).
history_s: 0.0            # the simulation starts at the scene's first frame (the log's pose)
horizon_s: null           # simulate to the scene's end (~25 s)
replan_every: 1           # frames between plans: 1 = replan at 10 Hz, executing the plan's first 0.1 s
reactive_agents: false    # true: logged vehicles follow their paths with IDM, never ahead of the log
idm:                      # pipelines.closed_loop.reactive.IDMConfig (the devkit's IDM agent defaults)
  accel_max: 1.0
  decel_comfort: 2.0
  headway_s: 1.5
  min_gap_m: 1.0
  exponent: 4.0
  lookahead_m: 60.0
  corridor_m: 0.5
  min_travel_m: 1.0
footprint: ${footprint}   # conf/footprint/lyft.yaml
nuplan_score: false       # nuPlan's closed-loop score: needs nuPlan's lane polygons, speed limits, roadblocks (Lyft has none)
offroad: lateral          # the paper's (after UrbanDriver): lateral deviation from the logged path
metrics:
  lateral_m: 2.0          # off-road: lateral deviation from the logged ego path
  l5kit_m: 4.0            # l5kit's validator: nearest logged ego position over the first 80 % of frames
  drivable_m: 0.3         # nuPlan's drivable_area_compliance (unused without a drivable area)
  discomfort_mps2: 3.0    # |acceleration| threshold per frame
  l5kit_horizon_frames: null  # l5kit's accounting (collision_l5kit_*, l5kit_failed) on the first N evaluated frames;
                              # 50 = l5kit's closed-loop notebooks (5 s at 10 Hz), null = the whole scene
