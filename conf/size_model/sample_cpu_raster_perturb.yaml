# @package _global_
# size=sample_cpu's Raster-perturb part (conf/size/sample_cpu.yaml has the run; no vector encoder, so none of its
# widths): the same 112 m square at half the resolution, and a ResNet of one bottleneck per stage, 16 wide.
model:
  inputs:
    raster:
      size_px: 112         # paper size 224
      pixel_m: 1.0         # paper size 0.5
  backbone:
    blocks: [1, 1, 1, 1]   # paper size [3, 4, 6, 3] (ResNet-50)
    width: 16              # paper size 64 (512 features out instead of 2048)
