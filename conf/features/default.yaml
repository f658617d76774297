# What the shards store and how samples are cut from them; shared by preprocessing, the datamodules and the
# closed-loop simulator. The counts the model reads (agents, lanes, crosswalks per frame, history length,
# feature widths, horizon) are stated once in conf/inputs/default.yaml, which every model's `inputs` composes: read
# here from the model (a model that changes a count cuts its samples for it); preprocessing, which has no model,
# points these four keys at the same file (conf/preprocess.yaml).
history_frames: ${model.inputs.agent_history}  # a scene needs this history plus the future (min_scene_frames)
agent_radius_m: 50.0      # agents farther from the ego are not selected
lane_points: ${model.inputs.lane_points}  # points per lane polyline in the shards
lane_radius_m: 35.0
crosswalk_points: ${model.inputs.crosswalk_points}  # points per crosswalk ring in the shards
crosswalk_radius_m: 35.0
future_steps: ${model.inputs.future_steps}  # 3 s at 5 Hz (also preprocessing's minimum scene length)
future_step_s: 0.2
frame_rate_hz: 10.0       # every dataset is stored at this rate (Lyft natively, nuPlan resampled)
