# Closed-loop simulation and metrics on nuPlan (the devkit's closed-loop conventions).
history_s: 2.0            # 2 s of logged history the policy observes before it drives
horizon_s: 15.0           # 15 s scenarios at 10 Hz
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
footprint: ${footprint}   # conf/footprint/nuplan.yaml: the Pacifica
nuplan_score: true        # nuPlan's closed-loop score per scene (CLS-NR with log-replayed agents): report.json's cls_nr,
                          # per_scene.csv's nuplan_* columns (pipelines/closed_loop/nuplan_score.py, docs/evaluation.md)
offroad: drivable         # drivable_area_compliance: a footprint corner > 0.3 m outside the drivable area
metrics:
  lateral_m: 2.0
  l5kit_m: 4.0
  drivable_m: 0.3
  discomfort_mps2: 3.0
  l5kit_horizon_frames: null  # l5kit's accounting (collision_l5kit_*, l5kit_failed) on the first N evaluated frames;
                              # 50 = l5kit's closed-loop notebooks (5 s at 10 Hz), null = the whole scene
