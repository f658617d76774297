# The paper's input representation (hyper-parameter table and text); shared by preprocessing, the
# datamodules and the closed-loop simulator, so the same numbers build training samples and online features.
history_frames: 12        # agent history frames (paper table)
agent_feat_dim: 7         # x, y, cos yaw, sin yaw, vx, vy, category
max_agents: 30
agent_radius_m: 50.0
lane_points: 20           # points per lane polyline
lane_feat_dim: 10         # centre x, y; left x, y; right x, y; light green, yellow, red, unknown
max_lanes: 30
lane_radius_m: 35.0
crosswalk_points: 13
cross_feat_dim: 5         # x, y, dx, dy to the next point, valid
max_crosswalks: 12
crosswalk_radius_m: 35.0
future_steps: 15          # 3 s at 5 Hz
future_step_s: 0.2
frame_rate_hz: 10.0       # every dataset is stored at this rate (Lyft natively, nuPlan resampled)
