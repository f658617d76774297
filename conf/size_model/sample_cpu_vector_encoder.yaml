# @package _global_
# size=sample_cpu's widths and depths of PhysVarMix's vector scene encoder (modules/scene_encoder.py), for the models
# built on it: their conf/size_model/sample_cpu_<model>.yaml include this file (a model without the encoder, such
# as Raster-perturb's ResNet, does not, and gets no transformer keys).
model:
  transformer:
    d_model: 64            # paper 128
    num_heads: 4           # paper 8
    dim_feedforward: 64    # paper 128
  encoder:
    local_layers: 1        # paper 6
    global_layers: 1       # paper 6
