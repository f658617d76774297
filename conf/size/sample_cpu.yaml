# @package _global_
# The model family sized for a 2-core CPU (size=sample_cpu; experiment=sample_cpu is this plus a training run):
# every part of the model is on; only widths, depths and the run length are smaller. The model's own parts of the
# size (PhysVarMix: the causal window and network; the vector encoder's widths, shared by the models built on it:
# conf/size_model/sample_cpu_vector_encoder.yaml) are conf/size_model/sample_cpu_<model>.yaml, which train.yaml
# adds for the chosen model.
model:
  optim:
    lr: 1.0e-3             # paper size: 5e-4
    warmup_steps: 50       # paper size: 500
datamodule:
  global_batch_size: 16
trainer:
  max_steps: 1000
  val_check_interval: 250  # divides max_steps: the last step is validated and checkpointed
  limit_val_batches: 10
