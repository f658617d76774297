# Closed-loop simulation and metrics on Lyft (l5kit's closed loop; the paper's Table 1 definitions).
history_s: 0.0            # the simulation starts at the scene's first frame (the log's pose)
horizon_s: null           # simulate to the scene's end (~25 s)
replan_every: 1           # frames between plans: 1 = replan at 10 Hz, executing the plan's first 0.1 s
reactive_agents: false    # true: vehicles are driven by IDM (reactive_model says how)
reactive_model: logged_path  # logged_path: along their logged paths, never ahead of the log (reactive.py);
                          # lane_graph: nuPlan's CLS-R agents along the lane graph (idm_agents.py; report key cls_r;
                          # needs lane polygons, which Lyft lacks)
ego_controller: perfect   # perfect: the ego is put on the plan one frame later; lqr: nuPlan's two-stage controller
                          # (LQR tracker + kinematic bicycle, pipelines/closed_loop/tracker.py) drives it
lqr:                      # pipelines.closed_loop.tracker.LQRConfig: the devkit's tracker/lqr_tracker.yaml
  q_longitudinal: 10.0    # velocity error weight
  r_longitudinal: 1.0     # acceleration weight
  q_lateral_error: 1.0    # q_lateral: [lateral error, heading error, steering angle]
  q_heading_error: 10.0
  q_steering_angle: 0.0
  r_lateral: 1.0          # steering-rate weight
  discretization_s: 0.1   # s: the tracker's step and the reference's resampling
  tracking_horizon: 10    # steps the one-step LQR looks ahead
  jerk_penalty: 1.0e-4    # velocity-profile fit
  curvature_rate_penalty: 1.0e-2  # curvature-profile fit
  stopping_gain: 0.5      # P controller near a stop
  stopping_velocity: 0.2  # m/s: below it (current and reference speed) the P controller drives
bicycle:                  # pipelines.closed_loop.tracker.BicycleConfig: the Ford Fusion (docs/paper-notes.md)
  wheelbase: 2.85         # m: Ford's specification (112.2 in); l5kit's ego extent 4.87 x 1.85 is the Fusion's
  rear_axle_offset: 1.425 # m from the box centre (the pose) back to the rear axle: half the wheelbase
  max_steering_angle: 1.0471975511965976  # pi / 3: KinematicBicycleModel's defaults (kinematic_bicycle.py)
  accel_time_constant: 0.2      # s: low-pass filter on the acceleration
  steering_time_constant: 0.05  # s: on the steering angle
idm:                      # pipelines.closed_loop.reactive.IDMConfig (the devkit's IDM agent defaults)
  accel_max: 1.0
  decel_comfort: 2.0
  headway_s: 1.5
  min_gap_m: 1.0
  exponent: 4.0
  lookahead_m: 60.0
  corridor_m: 0.5
  min_travel_m: 1.0
idm_agents:               # pipelines.closed_loop.idm_agents.IDMAgentsConfig: the devkit's idm_agents_observation.yaml
  target_velocity: 10.0   # m/s where the lane has no speed limit
  min_gap_to_lead_agent: 1.0  # m
  headway_time: 1.5       # s
  accel_max: 1.0          # m/s^2
  decel_max: 2.0          # m/s^2
  minimum_path_length: 20.0   # m of route kept ahead
  radius: 100.0           # m from the ego beyond which an agent is removed
  max_route_len: 5        # IDMAgent's default: edges remembered (red connectors looked for)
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
