# What the shards store and how samples are cut from them; shared by preprocessing, the datamodules and the
# closed-loop simulator. The counts the model reads (agents, lanes, crosswalks per frame, history length,
# feature widths) are the model's: conf/model/physvarmix.yaml `inputs` (one source of truth).
history_frames: 12        # preprocessing: a scene needs this history plus the future to be kept (min_scene_frames)
agent_radius_m: 50.0      # agents farther from the ego are not selected
lane_points: 20           # points per lane polyline in the shards (must equal model.inputs.lane_points)
lane_radius_m: 35.0
crosswalk_points: 13      # points per crosswalk ring in the shards (must equal model.inputs.crosswalk_points)
crosswalk_radius_m: 35.0
future_steps: 15          # 3 s at 5 Hz (preprocessing's minimum scene length; the model's is inputs.future_steps)
future_step_s: 0.2
frame_rate_hz: 10.0       # every dataset is stored at this rate (Lyft natively, nuPlan resampled)
