# The ring-road seed study (python -m pipelines.ring_road.study; docs/ring-road.md "The MPC question"): each
# variant is PhysVarMix trained with these overrides of conf/ring_road/main.yaml, and every trained model is
# driven twice, with its MPC on and off (the 2 x 2 of trained / evaluated with the MPC). `bc_perturb` is the
# reference row. Training seeds are the unit of the statistics (a seed's 100 rollouts are one path rotated).
m: methods.physvarmix.module
# The study's base is the MPC step of 0.2 s, the ring road's until 2026-12-22 (now the table's 0.1 s, which is the
# dt_0.1 row): every variant but dt_0.1 names it, so each stored row reruns as it was measured.
dt: ${m}.mpc.dt=0.2
variants:
  physvarmix: ["${dt}"]                          # the base: trained through the MPC
  carried: ["${dt}"]                             # the base trained again: its mpc_carried mode is the point
  no_mpc: ["${dt}", "${m}.mpc.enabled=false"]    # trained on the references (Table 2's w/o MPC)
  aux_0.1: ["${dt}", "${m}.loss.aux_weight=0.1"]
  aux_0.03: ["${dt}", "${m}.loss.aux_weight=0.03"]
  aux_mean_detached: ["${dt}", "+${m}.loss.aux_mean_detached=true"]
  top_mean_loss: ["${dt}", "+${m}.loss.trajectory_loss_on=top_mean"]
  regularisers_0.1: ["${dt}", "${m}.mpc.acc_w=0.01", "${m}.mpc.yaw_vel_w=0.01", "${m}.mpc.yaw_acc_w=0.01",
                     "${m}.mpc.control_w=0.001", "${m}.mpc.yaw_control_w=0.0001", "${m}.mpc.jerk_w=0.001"]
  regularisers_0: ["${dt}", "${m}.mpc.acc_w=0", "${m}.mpc.yaw_vel_w=0", "${m}.mpc.yaw_acc_w=0",
                   "${m}.mpc.control_w=0", "${m}.mpc.yaw_control_w=0", "${m}.mpc.jerk_w=0"]
  dt_0.1: []                                     # the configuration as it is (dt 0.1)
