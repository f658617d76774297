# pipelines.closed_loop.footprint.EgoFootprint of nuPlan's Pacifica: poses are the rear axle, the box centre is
# 1.461 m ahead. Read by training (validation BEV figures), evaluation and python -m pipelines.visualise.
length: 5.176
width: 2.297
centre_offset: 1.461
