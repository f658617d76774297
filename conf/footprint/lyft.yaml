# pipelines.closed_loop.footprint.EgoFootprint of the Lyft ego: the pose is the box centre. Read by training
# (validation BEV figures), evaluation (conf/simulation/lyft.yaml) and python -m pipelines.visualise.
length: 4.87
width: 1.85
centre_offset: 0.0
