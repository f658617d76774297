# The platform's features per frame (pipelines/features.py builds them, the shards are cut for them), stated once:
# every model config composes this file into its `inputs` (core.contract.InputSpec) through its defaults list and
# overrides only a key it changes; preprocessing (conf/preprocess.yaml) composes it without a model, and
# conf/features/default.yaml reads the history, point counts and horizon from it.
num_agents: 30
agent_history: 12  # history frames for agents
agent_feat_dim: 7
num_lanes: 30
lane_points: 20
lane_feat_dim: 10
num_crosswalks: 12
crosswalk_points: 13
cross_feat_dim: 5
future_steps: 15  # the platform's horizon T, 3 s at 5 Hz (also preprocessing's minimum scene length)
