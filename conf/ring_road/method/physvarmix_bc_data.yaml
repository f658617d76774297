# @package _global_
# PhysVarMix on plain BC data: the physvarmix method's model, trained on the expert's own states only (no
# perturbation), the setting of the ring-road runs before the paper's augmentation was used. Needs physvarmix
# selected too (its module is read from there).
methods:
  physvarmix_bc_data:
    label: PhysVarMix (BC data)
    data:
      future_steps: ${methods.physvarmix.data.future_steps}
      perturb: null
    module: ${methods.physvarmix.module}
